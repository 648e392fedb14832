"""Homography benchmark datasets: HPatches (standard and rotated) and the generated ``aerial`` set.

A dataset is a list of ``Sequence``s: one reference image and target views, each with the
ground-truth homography that maps reference pixels to target pixels. Pixel coordinates put the
centre of the top-left pixel at (0, 0), the convention of OpenCV's warps and of the extractors.
Images are loaded lazily (``View.load``) so a full HPatches run never holds all images at once.

Dataset specs (``parse_dataset``): ``hpatches:DIR`` and ``aerial[:DIR]``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..errors import UserError
from ..features.rotation import rotate_image, rotation_on_canvas  # noqa: F401 (the benchmark's own API)
from .aerial_views import AerialConfig, make_view, resize_long_side

log = logging.getLogger(__name__)

SPLITS = ("standard", "rotated")
N_TARGETS = 5

# D2-Net's hpatches_sequences/download.sh deletes these 8 high-resolution sequences, which leaves
# 52 illumination + 56 viewpoint sequences (108, i.e. 540 pairs). Everyone citing HPatches MMA
# (D2-Net, RoRD, DRKF) uses that 108-sequence set.
HPATCHES_EXCLUDED = (
    "i_contruction", "i_crownnight", "i_dc", "i_pencils", "i_whitebuilding",
    "v_artisans", "v_astronautis", "v_talent",
)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".ppm", ".tif", ".tiff", ".bmp")
REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_AERIAL_DIR = Path("../shared/datasets/caliterra/images")  # relative to the repo root
GENERATOR_VERSION = 1  # bump when view generation changes, so stale caches are not reused


@dataclass
class View:
    """An image of a sequence: a cache key unique within a run, and a loader (gray uint8 HxW)."""

    key: str
    load: Callable[[], np.ndarray]


@dataclass
class Sequence:
    """A reference view and its targets; ``homographies[k]`` maps reference px to ``targets[k]`` px."""

    name: str
    group: str
    reference: View
    targets: list[View]
    homographies: list[np.ndarray]
    meta: list[dict] = field(default_factory=list)
    # in-plane angle (deg) applied to each target on load, on an expanded canvas; None = none
    rotations: list[float] | None = None

    @property
    def n_pairs(self) -> int:
        return len(self.targets)

    def target(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Target ``k`` (0-based) as gray uint8 and its ground truth (3, 3) reference -> target."""
        img = self.targets[k].load()
        H = np.asarray(self.homographies[k], dtype=np.float64)
        if self.rotations is not None:
            img, R = rotate_image(img, self.rotations[k])
            H = R @ H
        return img, H


def read_gray(path: str | Path) -> np.ndarray:
    """An image file as grayscale uint8; ``UserError`` when it cannot be read."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise UserError(f"cannot read image {path}")
    return img


def item_rng(seed: int, *names: str | int) -> np.random.Generator:
    """A generator seeded by ``seed`` and names: the same draw for an item whatever else is run
    (so ``--max-images`` or a missing sequence never shifts the angles of the others)."""
    parts = [int(seed) & 0xFFFFFFFF]
    parts += [zlib.crc32(str(n).encode()) for n in names]
    return np.random.default_rng(parts)


def rotated_angle(seed: int, sequence: str, target: int) -> float:
    """The in-plane angle (degrees, uniform in [0, 360)) of one target of the rotated variant."""
    return float(item_rng(seed, "rotated", sequence, target).uniform(0.0, 360.0))


def rotate_sequences(sequences: list[Sequence], seed: int = 0) -> tuple[list[Sequence], dict]:
    """The rotated (RoRD-style) variant: each target rotated in-plane by its own angle, uniform in
    [0, 360), about its centre on an expanded canvas; ground truth composed as ``R @ H`` (done by
    ``Sequence.target``). Returns the sequences and a manifest of the angles."""
    out, manifest = [], {"seed": seed, "canvas": "expanded", "angles_deg": {}}
    for seq in sequences:
        angles = [rotated_angle(seed, seq.name, k + 2) for k in range(seq.n_pairs)]
        manifest["angles_deg"][seq.name] = {str(k + 2): round(a, 6) for k, a in enumerate(angles)}
        targets = [View(f"{v.key}@rot{a:.6f}", v.load) for v, a in zip(seq.targets, angles)]
        out.append(Sequence(seq.name, seq.group, seq.reference, targets, list(seq.homographies),
                            list(seq.meta), rotations=angles))
    return out, manifest


# --------------------------------------------------------------------------------------------
# HPatches

def load_hpatches(root: str | Path, exclude: tuple[str, ...] = HPATCHES_EXCLUDED) -> list[Sequence]:
    """Sequences of a ``hpatches-sequences-release`` folder (``<seq>/1.ppm..6.ppm``, ``H_1_2..H_1_6``).

    The 8 sequences D2-Net removes are skipped by default: i_contruction, i_crownnight, i_dc,
    i_pencils, i_whitebuilding, v_artisans, v_astronautis, v_talent. Groups are ``i``
    (illumination) and ``v`` (viewpoint), from the name prefix.
    """
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"HPatches folder {root} does not exist")
    sequences = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        if d.name in exclude:
            continue
        images = [_find_image(d, i) for i in range(1, 7)]
        hfiles = [d / f"H_1_{i}" for i in range(2, 7)]
        if any(p is None for p in images) or not all(p.exists() for p in hfiles):
            log.warning("skipping incomplete HPatches sequence %s", d.name)
            continue
        hs = [np.loadtxt(p).reshape(3, 3) for p in hfiles]
        views = [View(f"hpatches/{d.name}/{p.name}", lambda p=p: read_gray(p)) for p in images]
        group = d.name.split("_", 1)[0] if "_" in d.name else "all"
        sequences.append(Sequence(d.name, group, views[0], views[1:], hs))
    if not sequences:
        raise UserError(f"no HPatches sequences (<seq>/1.ppm..6.ppm with H_1_k) found in {root}")
    return sequences


def _find_image(folder: Path, index: int) -> Path | None:
    for suffix in (".ppm",) + IMAGE_SUFFIXES:
        p = folder / f"{index}{suffix}"
        if p.exists():
            return p
    return None


# --------------------------------------------------------------------------------------------
# Aerial: random homographic + photometric views of real photos

def resolve_aerial_dir(path: str | Path | None) -> Path:
    """The aerial source folder: ``path`` as given (absolute, or relative to the working dir),
    or else relative to the repo root; default ``../shared/datasets/caliterra/images``."""
    if path in (None, ""):
        candidates = [REPO_ROOT / DEFAULT_AERIAL_DIR, Path.cwd() / DEFAULT_AERIAL_DIR]
        # the repo may be a worktree beside the main checkout; walk up for a shared/ folder
        candidates += [p / "shared/datasets/caliterra/images" for p in REPO_ROOT.parents]
    else:
        p = Path(path).expanduser()
        candidates = [p] if p.is_absolute() else [Path.cwd() / p, REPO_ROOT / p]
    for c in candidates:
        if c.is_dir():
            return c.resolve()
    raise UserError(f"aerial source folder not found (tried {', '.join(str(c) for c in candidates[:3])})")


def list_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def aerial_cache_name(source: Path, split: str, seed: int, cfg: AerialConfig) -> str:
    """Cache folder name that encodes the settings, so runs with other settings never collide."""
    digest = hashlib.sha1(json.dumps([str(source), cfg.to_dict(), GENERATOR_VERSION],
                                     sort_keys=True).encode()).hexdigest()[:8]
    return f"aerial-{split}-w{cfg.work_size}-seed{seed}-{digest}"


def build_aerial(source: str | Path | None, cache_dir: str | Path, split: str, seed: int = 0,
                 max_images: int | None = None, cfg: AerialConfig = AerialConfig()) -> tuple[list[Sequence], dict]:
    """Generate (or reuse from ``cache_dir``) the aerial split: per source image, its resized gray
    reference ``1.png`` and five views ``2.png..6.png`` with ``H_1_k``; returns sequences and the
    split's manifest (also written to ``<cache>/manifest.json``).

    Each image folder gets ``meta.json`` last, as its completeness marker: an interrupted run
    regenerates only the unfinished images, and a finished image is never regenerated.
    """
    if split not in SPLITS:
        raise UserError(f"unknown split {split!r}; choose from {SPLITS}")
    src_dir = resolve_aerial_dir(source)
    files = list_images(src_dir)
    if not files:
        raise UserError(f"no images in {src_dir}")
    if max_images:
        files = files[:max_images]
    root = Path(cache_dir) / aerial_cache_name(src_dir, split, seed, cfg)
    root.mkdir(parents=True, exist_ok=True)
    settings = {"source": str(src_dir), "split": split, "seed": seed, "generator_version": GENERATOR_VERSION,
                "config": cfg.to_dict()}
    manifest = {"settings": settings, "cache_dir": str(root), "images": {}}
    sequences = []
    for f in files:
        d = root / f.stem
        meta_path = d / "meta.json"
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else None
        if meta is None or meta.get("settings") != settings or \
                not all((d / f"{i}.png").exists() for i in range(1, N_TARGETS + 2)):
            meta = _generate_image(f, d, split, seed, cfg, settings)
        manifest["images"][f.stem] = meta
        # the reference is the same image in both splits, so its key omits the split
        views = [View(f"aerial/{src_dir}/{f.stem}/w{cfg.work_size}" if i == 1 else f"{root.name}/{f.stem}/{i}",
                      lambda p=d / f"{i}.png": read_gray(p)) for i in range(1, N_TARGETS + 2)]
        hs = [np.array(v["H"], dtype=np.float64) for v in meta["views"]]
        sequences.append(Sequence(f.stem, "all", views[0], views[1:], hs, meta["views"]))
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return sequences, manifest


def _generate_image(src_path: Path, out_dir: Path, split: str, seed: int, cfg: AerialConfig,
                    settings: dict) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "meta.json").unlink(missing_ok=True)
    src = resize_long_side(read_gray(src_path), cfg.work_size)
    cv2.imwrite(str(out_dir / "1.png"), src)
    views = []
    for k in range(2, N_TARGETS + 2):
        img, H, params = make_view(src, item_rng(seed, "aerial", split, src_path.stem, k), split, cfg)
        cv2.imwrite(str(out_dir / f"{k}.png"), img)
        np.savetxt(out_dir / f"H_1_{k}", H)
        views.append({"target": k, "H": H.tolist(), **params})
    meta = {"settings": settings, "source_image": src_path.name, "reference_size": [src.shape[1], src.shape[0]],
            "views": views}
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


# --------------------------------------------------------------------------------------------
# Dataset specs

def parse_dataset(spec: str) -> tuple[str, str | None]:
    """``hpatches:DIR`` / ``aerial[:DIR]`` -> (kind, dir or None)."""
    kind, _, path = spec.partition(":")
    kind = kind.strip().lower()
    if kind not in ("hpatches", "aerial"):
        raise UserError(f"unknown dataset {spec!r}; use hpatches:DIR or aerial[:DIR]")
    if kind == "hpatches" and not path:
        raise UserError("hpatches needs a folder: hpatches:DIR (the hpatches-sequences-release folder)")
    return kind, path or None


def load_split(spec: str, split: str, cache_dir: str | Path, seed: int = 0, max_images: int | None = None,
               cfg: AerialConfig = AerialConfig()) -> tuple[list[Sequence], dict]:
    """Sequences and manifest of one split of a dataset spec."""
    kind, path = parse_dataset(spec)
    if split not in SPLITS:
        raise UserError(f"unknown split {split!r}; choose from {SPLITS}")
    if kind == "aerial":
        return build_aerial(path, cache_dir, split, seed, max_images, cfg)
    sequences = load_hpatches(path)
    if max_images:
        sequences = sequences[:max_images]
    if split == "standard":
        return sequences, {"sequences": [s.name for s in sequences], "excluded": list(HPATCHES_EXCLUDED)}
    rotated, manifest = rotate_sequences(sequences, seed)
    manifest["excluded"] = list(HPATCHES_EXCLUDED)
    return rotated, manifest
