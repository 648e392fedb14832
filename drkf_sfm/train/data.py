"""Training pairs from real aerial photos under random homographies (SuperPoint/RoRD style).

Each sample is two crops of one photo: view 0 under a mild homography, view 1 under a strong one
with a 0-360 degree in-plane rotation, scale, shear and perspective, both with independent
photometric changes. ``H`` maps view-0 pixels to view-1 pixels (top-left pixel centre = 0, 0).
Samples are a pure function of (seed, index), so a resumed run sees exactly the same data.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import torch


DEFAULT_TRAIN_DIRS = ("seneca/images", "lewis/images")


def default_train_dirs() -> list[Path]:
    """``../shared/datasets/{seneca,lewis}/images`` next to the repository (never caliterra)."""
    here = Path(__file__).resolve()
    for root in [Path.cwd(), *here.parents]:
        base = root.parent / "shared" / "datasets"
        if (base / DEFAULT_TRAIN_DIRS[0]).is_dir():
            return [base / d for d in DEFAULT_TRAIN_DIRS]
        base = root / "shared" / "datasets"
        if (base / DEFAULT_TRAIN_DIRS[0]).is_dir():
            return [base / d for d in DEFAULT_TRAIN_DIRS]
    raise FileNotFoundError("default training images ../shared/datasets/{seneca,lewis} not found; "
                            "pass --images DIR")


def _read_gray(path: Path) -> np.ndarray:
    from ..features.images import read_image  # the one place that decodes images
    return read_image(path)


def _list(d: Path) -> list[str]:
    from ..features.images import list_images
    return list_images(d)


def load_images(dirs: list[Path], max_side: int = 1200, holdout_every: int = 10,
                split: str = "train") -> list[np.ndarray]:
    """Grayscale uint8 images of ``dirs``; every ``holdout_every``-th one is kept for validation."""
    out = []
    for d in dirs:
        if "caliterra" in str(d):
            raise ValueError("caliterra is the evaluation survey: never train on it")
        names = _list(Path(d))
        for i, name in enumerate(names):
            is_val = holdout_every > 0 and i % holdout_every == holdout_every - 1
            if (split == "val") != is_val:
                continue
            img = _read_gray(Path(d) / name)
            s = max_side / max(img.shape)
            if s < 1:
                img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
            out.append(img)
    if not out:
        raise ValueError(f"no training images found in {dirs}")
    return out


def photometric(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = img.astype(np.float32) / 255.0
    x = x * rng.uniform(0.6, 1.4) + rng.uniform(-0.2, 0.2)  # contrast, brightness
    x = np.clip(x, 0, 1) ** rng.uniform(0.7, 1.4)  # gamma
    if rng.random() < 0.4:
        sigma = rng.uniform(0.3, 1.5)
        x = cv2.GaussianBlur(x, (0, 0), sigma)
    x = x + rng.normal(0, rng.uniform(0, 0.03), x.shape).astype(np.float32)
    return np.clip(x, 0, 1)


def corner_targets(img: np.ndarray, mask: np.ndarray, max_corners: int) -> np.ndarray:
    """A (H, W) float map with 1 at Shi-Tomasi corners of ``img`` inside ``mask``, 0 elsewhere.

    The detector head is taught to fire on these (see losses.detector_bce): corners are
    rotation-covariant, well localised and cheap, which a self-supervised detector term did not
    give us in a CPU-sized training budget (docs/results.md, "Training ablation").
    """
    target = np.zeros(img.shape, np.float32)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    pts = cv2.goodFeaturesToTrack(img, max_corners, qualityLevel=0.01, minDistance=3, blockSize=3)
    if pts is not None:
        xy = np.round(pts[:, 0]).astype(int)
        xy = xy[(xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (xy[:, 0] < img.shape[1]) & (xy[:, 1] < img.shape[0])]
        xy = xy[inner[xy[:, 1], xy[:, 0]]]
        target[xy[:, 1], xy[:, 0]] = 1.0
    return target


def random_homography(rng: np.random.Generator, center: np.ndarray, out_size: int,
                      scale: float, rotation_deg: float, perspective: float = 0.0,
                      shear: float = 0.0) -> np.ndarray:
    """Source pixels -> crop pixels: rotate/scale/shear/perspective about ``center``."""
    t = math.radians(rotation_deg)
    c, s = math.cos(t), math.sin(t)
    A = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[1, shear, 0], [0, 1, 0], [0, 0, 1]])
    A = np.diag([scale, scale, 1.0]) @ A
    P = np.eye(3)
    P[2, :2] = rng.uniform(-perspective, perspective, 2)
    half = (out_size - 1) / 2
    to_origin = np.array([[1, 0, -center[0]], [0, 1, -center[1]], [0, 0, 1]])
    to_crop = np.array([[1, 0, half], [0, 1, half], [0, 0, 1]])
    return to_crop @ P @ A @ to_origin


class HomographyPairs(torch.utils.data.Dataset):
    """Deterministic pairs ``(image0, image1, H, mask0, mask1, corners0, corners1)`` of gray images."""

    def __init__(self, images: list[np.ndarray], crop: int = 192, seed: int = 0, length: int = 10**9,
                 max_rotation: float = 360.0, scale_range=(0.6, 1.5), base_scale=(0.4, 1.0)):
        self.images, self.crop, self.seed, self.length = images, crop, seed, length
        self.max_rotation, self.scale_range, self.base_scale = max_rotation, scale_range, base_scale

    def __len__(self) -> int:
        return self.length

    def geometry(self, index: int) -> tuple[np.random.Generator, int, np.ndarray, np.ndarray]:
        """(rng, photo index, H0, H1) of sample ``index``: photo pixels -> each view's pixels.
        The rng continues with the sample's photometric draws."""
        rng = np.random.default_rng([self.seed, index])
        i = int(rng.integers(len(self.images)))
        h, w = self.images[i].shape
        base = rng.uniform(*self.base_scale)
        margin = self.crop / base * 0.5
        cx = rng.uniform(min(margin, w / 2), max(w - margin, w / 2))
        cy = rng.uniform(min(margin, h / 2), max(h - margin, h / 2))
        center = np.array([cx, cy])
        H0 = random_homography(rng, center, self.crop, base * rng.uniform(0.9, 1.1),
                               rng.uniform(-10, 10), perspective=2e-4 * base)
        rel = math.exp(rng.uniform(math.log(self.scale_range[0]), math.log(self.scale_range[1])))
        H1 = random_homography(rng, center + rng.normal(0, 8 / base, 2), self.crop, base * rel,
                               rng.uniform(0, self.max_rotation), perspective=8e-4 * base,
                               shear=rng.uniform(-0.15, 0.15))
        return rng, i, H0, H1

    def render(self, img: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(view, valid mask) of ``img`` warped by ``H``, before photometric changes."""
        size = (self.crop, self.crop)
        clean = cv2.warpPerspective(img, H, size, flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.ones_like(img, dtype=np.uint8), H, size, flags=cv2.INTER_NEAREST) > 0
        return clean, mask

    def __getitem__(self, index: int):
        rng, i, H0, H1 = self.geometry(index)
        views, masks, corners = [], [], []
        for H in (H0, H1):
            clean, mask = self.render(self.images[i], H)
            corners.append(corner_targets(clean, mask, self.crop * self.crop // 64))
            views.append(photometric(clean, rng))
            masks.append(mask)
        H01 = H1 @ np.linalg.inv(H0)
        t = lambda a: torch.from_numpy(a)[None]  # noqa: E731
        return (t(views[0]), t(views[1]), torch.from_numpy(H01 / H01[2, 2]).float(),
                t(masks[0]), t(masks[1]), t(corners[0]), t(corners[1]))


def batch(dataset: HomographyPairs, step: int, batch_size: int):
    """The batch for ``step``: samples ``step*B .. step*B+B-1`` stacked."""
    items = [dataset[step * batch_size + i] for i in range(batch_size)]
    return [torch.stack(t) for t in zip(*items)]
