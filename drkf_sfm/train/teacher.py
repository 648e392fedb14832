"""The peer teachers: ALIKED-n16rot upright (DRKF v3, with its steerer) or its MOFA (DRKF v2).

``MOFA(I) = 1/N sum_n rot_{-n}(F(rot_n(I)))`` with N = 4 exact 90-degree turns (v2): the dense
score maps of the four turned copies are turned back and averaged, keypoints are the NMS peaks
of that average, and each keypoint's descriptor is the normalised mean of the four SDDH
descriptors computed at the same physical point in each turned copy. Averaging blurs the
targets (the teacher's own upright precision drops) and leaves a large common component in
the descriptors, so v3 takes the peer's own upright maps and descriptors (``turns=1``) and
lets a steerer carry them to any turn of the view (``train.distill_data``).

The peer is the project's own port of ALIKED (``models.aliked``, weights shipped in the
package), so the targets need nothing beyond the core install. They cost one (upright) or four
(MOFA) ALIKED passes per photo, so they are computed once per training photo and scale
(``compute_targets``) and stored; the student's training pairs warp photo and targets with the
same homography (``train.distill_data``), which teaches ``student(H(I)) ~ H(teacher(I))``
without re-running the teacher.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..atomic import atomic_path
from ..models.keypoints import refine_subpixel, rot90_points, simple_nms  # noqa: F401 (re-export)

TEACHER_PEER = "aliked-n16rot"
TEACHER_KEYPOINTS = 8192  # per 1200 x 900 photo: denser than inference, so every student cell sees some
TEACHER_SCALES = (1.0, 0.6)  # the student's views span about 0.4-1.2 of a photo's size


class PeerTeacher:
    """ALIKED-n16rot over ``turns`` exact quarter turns (4: MOFA, v2; 1: upright, v3);
    ``targets(gray)`` gives score map, keypoints and descriptors."""

    def __init__(self, peer: str = TEACHER_PEER, device: str = "cpu", turns: int = 4):
        from ..models.aliked import load_aliked

        if turns not in (1, 2, 4):
            raise ValueError(f"turns must be 1, 2 or 4 quarter turns, not {turns}")
        self.peer, self.device, self.turns = peer, torch.device(device), turns
        self.model = load_aliked(peer, self.device)

    @torch.no_grad()
    def targets(self, gray: np.ndarray, max_keypoints: int = TEACHER_KEYPOINTS,
                nms_radius: int = 2, border: int = 4) -> dict[str, np.ndarray]:
        """Teacher targets of a uint8 (H, W) image: ``scores`` (H, W) float16 (the score map,
        averaged over the turns), ``keypoints`` (K, 2) float32 x, y px, ``keypoint_scores``
        (K,) and ``descriptors`` (K, 128) float16, unit length."""
        h, w = gray.shape
        image = torch.from_numpy(gray).to(self.device, torch.float32).div_(255.0)
        image = image[None, None].expand(1, 3, h, w)
        step = 4 // self.turns
        maps, score = [], torch.zeros(1, 1, h, w, device=self.device)
        for k in range(0, 4, step):
            fm, sm = self.model.dense(torch.rot90(image, k, dims=(-2, -1)).contiguous())
            maps.append((k, fm[0]))
            score += torch.rot90(sm, -k, dims=(-2, -1))
        score /= self.turns
        nms = simple_nms(score, nms_radius)[0, 0]
        nms[:border], nms[h - border:], nms[:, :border], nms[:, w - border:] = 0, 0, 0, 0
        vals, idx = nms.reshape(-1).topk(min(max_keypoints, h * w))
        keep = vals > 0
        vals, idx = vals[keep], idx[keep]
        xy = torch.stack([idx % w, idx // w], 1).float()
        xy = refine_subpixel(score[0, 0], xy)
        desc = 0
        for k, fm in maps:
            desc = desc + self.model.describe(fm, rot90_points(xy, k, w, h))
        desc = F.normalize(desc, dim=1)
        return {"scores": score[0, 0].cpu().numpy().astype(np.float16),
                "keypoints": xy.cpu().numpy().astype(np.float32),
                "keypoint_scores": vals.cpu().numpy().astype(np.float32),
                "descriptors": desc.cpu().numpy().astype(np.float16)}


def level_image(gray: np.ndarray, scale: float) -> np.ndarray:
    """The photo at a teacher scale (INTER_AREA; the distillation data resizes the same way)."""
    if scale == 1.0:
        return gray
    h, w = gray.shape
    return cv2.resize(gray, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)


def image_key(gray: np.ndarray) -> str:
    """Targets are keyed by the pixels they were made from, so a changed photo never reuses them."""
    return hashlib.sha1(gray.tobytes() + str(gray.shape).encode()).hexdigest()[:16]


@dataclass
class TargetStore:
    """A folder of per-photo, per-scale ``.npz`` targets, written atomically (resumable, and
    safe for several writer processes: each photo is one file)."""

    root: Path

    def path(self, gray: np.ndarray, scale: float) -> Path:
        return Path(self.root) / f"{image_key(gray)}-s{scale:g}.npz"

    def has(self, gray: np.ndarray, scale: float) -> bool:
        return self.path(gray, scale).is_file()

    def save(self, gray: np.ndarray, scale: float, targets: dict[str, np.ndarray]) -> Path:
        path = self.path(gray, scale)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, scale=np.float32(scale), **targets)
        return path

    def load(self, gray: np.ndarray, scale: float) -> dict[str, np.ndarray]:
        with np.load(self.path(gray, scale)) as z:
            return {k: z[k] for k in z.files}


def compute_targets(images: list[np.ndarray], store: TargetStore, scales=TEACHER_SCALES,
                    shard: tuple[int, int] = (0, 1), device: str = "cpu", progress: bool = True,
                    turns: int = 4) -> int:
    """Compute the missing targets of ``images`` at every scale; returns how many were made.

    ``shard=(i, n)`` takes every n-th (photo, scale) job starting at i, so n processes can
    share the work; finished files are skipped, so an interrupted run resumes.
    """
    from tqdm import tqdm

    jobs = [(i, s) for s in scales for i in range(len(images))][shard[0]::shard[1]]
    todo = [(i, s) for i, s in jobs if not store.has(images[i], s)]
    if not todo:
        return 0
    teacher = PeerTeacher(device=device, turns=turns)
    for i, s in tqdm(todo, desc=f"teacher targets {shard[0]}/{shard[1]}", disable=not progress):
        store.save(images[i], s, teacher.targets(level_image(images[i], s)))
    return len(todo)
