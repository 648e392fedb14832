"""The DiverseBEV protocol: ground truth and rotation-binned pairs from any GPS-tagged survey.

``build(images, output)`` (``drkf-sfm bev-build``) reconstructs the survey with GPS priors,
geo-registers it and writes ``OUTPUT/bev.json``; ``evaluate(bev, methods, results)``
(``drkf-sfm bev-eval``) estimates the relative pose of every pair from each method's mutual-NN
matches and scores the pose mAA (``pose.py``). Layout of a BEV folder::

    sfm/                 the reconstruction (drkf_sfm.sfm.reconstruct; resumable, reusable)
    undistorted/images/  the photos undistorted to PINHOLE (pycolmap.undistort_images)
    undistorted/sparse/  the same model with PINHOLE cameras
    depth/NAME.npz       sparse depth maps;  synthetic/NAME.png  rolled pictures
    bev.json             ground truth + pairs;  pairs_per_bin.png  histogram

``bev.json``::

    {"images": {NAME: {"K": 3x3, "R": 3x3, "t": [3], "center": [3], "file": str, "depth": str|null}},
     "pairs": [{"image0", "image1", "rotation_deg", "distance_m", "synthetic"}],
     "meta": {"origin", "options", "counts_per_bin", ...}}

- **Cameras.** ``R``, ``t`` are COLMAP's ``cam_from_world`` (``x_cam = R X + t``) in the local
  ENU frame of ``meta.origin`` (metres, x east, y north, z up); ``center = -R^T t``. ``K`` is
  the PINHOLE matrix of the *undistorted* picture ``file``: the model's lens distortion is
  removed by ``pycolmap.undistort_images`` rather than ignored, so the pinhole model is exact.
  ``K`` uses the extractors' pixel convention (top-left pixel centre at (0, 0)), i.e. COLMAP's
  cx, cy minus 0.5. Paths are relative to the folder of ``bev.json``.
- **Depth.** ``depth`` is a float32 (H, W) map in metres (z in the camera frame, 0 = unknown),
  saved with ``numpy.savez_compressed`` under the key ``depth`` (read it with ``load_depth``).
  It is a z-buffer of the 3D points the image itself observes in the sparse model, projected
  with K, R, t into the pixel that contains them: sparse, but exact (no dense MVS on CPU).
- **Rotation angle.** ``rotation_deg`` is the in-plane angle of ``R_rel = R1 R0^T``
  (cam1_from_cam0): with ``M`` its upper-left 2x2 block, ``atan2(M10 - M01, M00 + M11)`` in
  [0, 360). It is the angle of the rotation about the optical axis that best fits ``M`` (the
  conformal part of M). For ``R1 = Rz(a) R0`` it is exactly ``a``; swapping the images gives
  ``360 - a``; for any R_rel, ``Rz(phi) R_rel`` has angle ``+ phi`` exactly (so a synthetic roll
  moves a pair to a chosen bin), and it does not depend on the world frame. It is well defined
  while the optical axes are not far apart (nadir and near-nadir views); image content of
  camera 0 appears rotated by +angle (x towards y, i.e. clockwise on screen) in camera 1.
- **Pairs.** Candidates are registered pairs (image0 < image1 by name) whose centres are
  ``min_dist``..``max_dist`` metres apart and share at least ``min_covisible`` observed 3D
  points. Bin k holds angles in ``[k bin_deg, (k+1) bin_deg)``; each bin keeps up to
  ``pairs_per_bin`` candidates drawn without replacement with ``numpy.random.default_rng(seed)``.
- **Synthetic roll** (``synthetic_roll=True``): a lawn-mower survey only fills the bins near 0
  and 180 degrees. Every bin short of ``pairs_per_bin`` is topped up with candidates (drawn
  with a second, seeded generator) whose second picture is rotated in-plane by
  ``phi = target - rotation_deg`` (target uniform inside the bin) about its principal point
  on an expanded canvas (nothing cut): pixel' = K' Rz(phi) K^-1 pixel, with R' = Rz(phi) R,
  t' = Rz(phi) t and K' = K with the principal point moved to the new canvas. The picture is
  resampled bilinearly and written as a lossless gray PNG; its depth map is re-rendered from
  the same observed points through the new camera (exactly the rotated map, no resampling).
  Synthetic pictures get their own ``images`` entry and their pairs ``synthetic: true``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import cv2
import numpy as np
import pycolmap

from ..atomic import atomic_path, write_json
from ..errors import UserError
from ..sfm.database import DEFAULT_CAMERA_MODEL
from . import pose

logger = logging.getLogger(__name__)

BEV_JSON = "bev.json"
HISTOGRAM_PNG = "pairs_per_bin.png"
IMAGE_KEYS = ("K", "R", "t", "center", "file", "depth")
PAIR_KEYS = ("image0", "image1", "rotation_deg", "distance_m", "synthetic")
FORMAT_VERSION = 1

# Shared observed 3D points below which a pair is not worth matching: a few dozen points
# already mean a clear overlap in these sparse models (~500 observations per image).
DEFAULT_MIN_COVISIBLE = 30
# A match is "correct" in the pictures when its depth-based reprojection is this close (px).
CORRECT_PX = 1.5
# Sparse depth: a keypoint takes the depth of the nearest depth sample within this radius (px).
DEPTH_RADIUS_PX = 10.0


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------

def rotz(phi_deg: float) -> np.ndarray:
    """Rotation by ``phi_deg`` about the camera z (optical) axis: x towards y."""
    a = math.radians(phi_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def inplane_angle_deg(R0: np.ndarray, R1: np.ndarray) -> float:
    """In-plane angle in [0, 360) of ``R1 R0^T`` (module docstring: "Rotation angle")."""
    M = np.asarray(R1, np.float64) @ np.asarray(R0, np.float64).T
    a = math.degrees(math.atan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1])) % 360.0
    return 0.0 if a >= 360.0 else a  # -1e-17 % 360 rounds to 360.0


def num_bins(bin_deg: float) -> int:
    """Bins covering [0, 360)."""
    if not 0 < bin_deg <= 360:
        raise UserError(f"--bin-deg must be in (0, 360], not {bin_deg}")
    return int(math.ceil(360.0 / bin_deg - 1e-9))


def bin_index(rotation_deg: float, bin_deg: float) -> int:
    """Bin of an angle in [0, 360): ``floor(angle / bin_deg)``."""
    return min(int((rotation_deg % 360.0) // bin_deg), num_bins(bin_deg) - 1)


def bin_label(k: int, bin_deg: float) -> str:
    """Key of bin ``k`` in JSON: its lower edge in degrees (``"0"``, ``"10"``, ``"22.5"``)."""
    return f"{k * bin_deg:g}"


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and depths z (N,) of world points X (N, 3) in a pinhole camera."""
    Xc = np.asarray(X, np.float64).reshape(-1, 3) @ np.asarray(R, np.float64).T + np.asarray(t)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = Xc @ np.asarray(K, np.float64).T
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def roll_camera(K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int,
                phi_deg: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int], np.ndarray]:
    """The camera of a picture rolled by ``phi_deg`` about its principal point.

    Returns K' (principal point moved to the expanded canvas), R' = Rz R, t' = Rz t, the
    canvas size (width, height) that holds the whole rotated picture, and the 2x3 affine
    pixel map ``A = K' Rz K^-1`` (source pixel -> rolled pixel, (0, 0)-centred pixels).
    """
    K = np.asarray(K, np.float64)
    Rz = rotz(phi_deg)
    A0 = K @ Rz @ np.linalg.inv(K)  # about the principal point, on the source canvas
    # pixel-area corners: the picture covers [-0.5, w - 0.5] x [-0.5, h - 0.5]
    corners = np.array([[-0.5, -0.5, 1], [width - 0.5, -0.5, 1], [-0.5, height - 0.5, 1],
                        [width - 0.5, height - 0.5, 1]]) @ A0.T
    lo, hi = corners[:, :2].min(0), corners[:, :2].max(0)
    size = tuple(int(v) for v in np.ceil(hi - lo - 1e-6))
    shift = -0.5 - lo
    K2 = K.copy()
    K2[0, 2] += shift[0]
    K2[1, 2] += shift[1]
    A = (K2 @ Rz @ np.linalg.inv(K))[:2]
    return K2, Rz @ np.asarray(R, np.float64), Rz @ np.asarray(t, np.float64), size, A


def roll_image(image: np.ndarray, A: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Warp ``image`` with the 2x3 pixel map ``A`` onto a (width, height) canvas (black fill)."""
    return cv2.warpAffine(image, np.asarray(A, np.float64), tuple(size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def sparse_depth(K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int,
                 X: np.ndarray) -> np.ndarray:
    """Z-buffer (H, W) float32 of points X (N, 3): nearest depth per pixel, 0 where none."""
    uv, z = project(K, R, t, X)
    col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)  # the pixel containing uv
    ok = (z > 0) & np.isfinite(col) & np.isfinite(row) & (col >= 0) & (col < width) \
        & (row >= 0) & (row < height)
    depth = np.full((height, width), np.inf, np.float32)
    np.minimum.at(depth, (row[ok].astype(int), col[ok].astype(int)), z[ok].astype(np.float32))
    depth[np.isinf(depth)] = 0.0
    return depth


def save_depth(path: Path, depth: np.ndarray) -> None:
    """Write a depth map as compressed .npz (key ``depth``), atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, ".npz") as tmp:
        np.savez_compressed(tmp, depth=np.asarray(depth, np.float32))


def load_depth(path: str | Path) -> np.ndarray:
    """A depth map written by ``save_depth``: float32 (H, W) metres, 0 = unknown."""
    with np.load(path) as f:
        return np.asarray(f["depth"], np.float32)


def depth_at(depth: np.ndarray, xy: np.ndarray, radius: float = DEPTH_RADIUS_PX) -> np.ndarray:
    """Depth of points (N, 2) from a sparse map: nearest sample within ``radius`` px, else NaN.

    A distance transform with labels finds, for every pixel, the nearest pixel with depth.
    """
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    out = np.full(len(xy), np.nan)
    has = depth > 0
    if not has.any() or not len(xy):
        return out
    src = np.where(has, 255, 0).astype(np.uint8)  # zeros = samples for distanceTransform
    src = 255 - src
    dist, labels = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5,
                                                   labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(labels.max() + 1, np.float32)
    lut[labels[has]] = depth[has]
    h, w = depth.shape
    c = np.floor(xy[:, 0] + 0.5).astype(int)
    r = np.floor(xy[:, 1] + 0.5).astype(int)
    inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
    ok = np.zeros(len(xy), bool)
    ok[inside] = dist[r[inside], c[inside]] <= radius
    out[ok] = lut[labels[r[ok], c[ok]]]
    return out


def reprojection_errors(kp0: np.ndarray, kp1: np.ndarray, depth0: np.ndarray,
                        cam0: Mapping[str, Any], cam1: Mapping[str, Any],
                        radius: float = DEPTH_RADIUS_PX) -> np.ndarray:
    """Pixel distance (M,) from kp1 to kp0 lifted with its depth and projected into image 1.

    NaN where kp0 has no depth sample within ``radius``. Cameras are ``bev.json`` entries.
    """
    kp0 = np.asarray(kp0, np.float64).reshape(-1, 2)
    z = depth_at(depth0, kp0, radius)
    K0, R0, t0 = (np.asarray(cam0[k], np.float64) for k in ("K", "R", "t"))
    rays = np.concatenate([kp0, np.ones((len(kp0), 1))], 1) @ np.linalg.inv(K0).T
    X = (rays * z[:, None] - t0) @ R0  # R0^T (x_cam - t0), row-wise
    uv, zz = project(cam1["K"], cam1["R"], cam1["t"], X)
    err = np.linalg.norm(uv - np.asarray(kp1, np.float64).reshape(-1, 2), axis=1)
    err[~np.isfinite(z) | (zz <= 0)] = np.nan
    return err


# --------------------------------------------------------------------------------------------
# Views and pair selection
# --------------------------------------------------------------------------------------------

@dataclass
class View:
    """One registered, undistorted image: its exact pinhole camera and observed 3D points."""

    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    point_ids: frozenset[int] = field(default_factory=frozenset)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


@dataclass(frozen=True)
class Candidate:
    """A pair that passed the distance and co-visibility rules (image0 < image1)."""

    image0: str
    image1: str
    rotation_deg: float
    distance_m: float
    covisible: int


def _is_pinhole(cam: pycolmap.Camera, K: np.ndarray) -> bool:
    """True if the camera projects like ``K`` alone (PINHOLE, or a model with zero distortion,
    which the undistorter copies unchanged)."""
    g = np.linspace(-0.6, 0.6, 5)
    rays = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    rays = np.c_[rays * [cam.width / K[0, 0], cam.height / K[1, 1]], np.ones(len(rays))]
    uv = rays @ K.T
    return bool(np.allclose(cam.img_from_cam(rays), uv[:, :2] / uv[:, 2:], atol=1e-6))


def views_from_reconstruction(rec: pycolmap.Reconstruction) -> dict[str, View]:
    """Registered images of a PINHOLE (undistorted) model as ``View``s, K in (0, 0) pixels."""
    views = {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        K = np.array(cam.calibration_matrix(), np.float64)
        if not _is_pinhole(cam, K):
            raise UserError(f"camera of {im.name} ({cam.model.name}) has distortion; expected "
                            "an undistorted reconstruction")
        K[0, 2] -= 0.5  # COLMAP puts the top-left pixel centre at (0.5, 0.5)
        K[1, 2] -= 0.5
        T = im.cam_from_world()
        ids = frozenset(int(p.point3D_id) for p in im.points2D if p.has_point3D())
        views[im.name] = View(im.name, K, np.array(T.rotation.matrix(), np.float64),
                              np.array(T.translation, np.float64), int(cam.width),
                              int(cam.height), ids)
    return views


def candidate_pairs(views: Mapping[str, View], min_dist: float = 20.0, max_dist: float = 50.0,
                    min_covisible: int = DEFAULT_MIN_COVISIBLE) -> list[Candidate]:
    """All pairs min_dist <= |C0 - C1| <= max_dist metres sharing >= min_covisible points,
    sorted by (image0, image1)."""
    if min_dist > max_dist:
        raise UserError(f"--min-dist ({min_dist}) is larger than --max-dist ({max_dist})")
    names = sorted(views)
    out = []
    for i, a in enumerate(names):
        va = views[a]
        for b in names[i + 1:]:
            vb = views[b]
            d = float(np.linalg.norm(va.center - vb.center))
            if not min_dist - 1e-9 <= d <= max_dist + 1e-9:  # inclusive, despite rounding
                continue
            shared = len(va.point_ids & vb.point_ids)
            if shared < min_covisible:
                continue
            out.append(Candidate(a, b, inplane_angle_deg(va.R, vb.R), d, shared))
    return out


def bin_candidates(candidates: Iterable[Candidate], bin_deg: float) -> list[list[Candidate]]:
    """Candidates grouped by rotation bin (list index = bin), each in input order."""
    bins: list[list[Candidate]] = [[] for _ in range(num_bins(bin_deg))]
    for c in candidates:
        bins[bin_index(c.rotation_deg, bin_deg)].append(c)
    return bins


def sample_pairs(candidates: Sequence[Candidate], bin_deg: float = 10.0,
                 pairs_per_bin: int = 25, seed: int = 0) -> list[Candidate]:
    """Up to ``pairs_per_bin`` candidates per bin, drawn without replacement, seeded.

    The draw depends only on the candidates (sorted first), ``bin_deg``, cap and seed.
    Returned in bin order, then in drawn order.
    """
    if pairs_per_bin < 1:
        raise UserError(f"--pairs-per-bin must be at least 1, not {pairs_per_bin}")
    rng = np.random.default_rng(seed)
    ordered = sorted(candidates, key=lambda c: (c.image0, c.image1))
    out: list[Candidate] = []
    for members in bin_candidates(ordered, bin_deg):
        if not members:
            continue
        take = rng.permutation(len(members))[:pairs_per_bin]
        out.extend(members[i] for i in take)
    return out


@dataclass(frozen=True)
class SyntheticPlan:
    """A real candidate whose image1 gets rolled by ``roll_deg`` to land in bin ``bin``."""

    source: Candidate
    roll_deg: float
    target_deg: float
    bin: int


def plan_synthetic(candidates: Sequence[Candidate], selected: Sequence[Candidate],
                   bin_deg: float = 10.0, pairs_per_bin: int = 25, seed: int = 0
                   ) -> list[SyntheticPlan]:
    """Synthetic pairs that top every bin up to ``pairs_per_bin`` (seeded, deterministic).

    Sources are drawn without replacement per bin (with replacement only when a bin needs more
    than there are candidates); the target angle is uniform inside the bin.
    """
    if not candidates:
        return []
    rng = np.random.default_rng([seed, 1])  # its own stream: the real draw is unaffected
    ordered = sorted(candidates, key=lambda c: (c.image0, c.image1))
    have = [0] * num_bins(bin_deg)
    for c in selected:
        have[bin_index(c.rotation_deg, bin_deg)] += 1
    plans = []
    for k, n in enumerate(have):
        need = pairs_per_bin - n
        if need <= 0:
            continue
        idx = rng.choice(len(ordered), size=need, replace=need > len(ordered))
        lo, hi = k * bin_deg, min((k + 1) * bin_deg, 360.0)
        for i in idx:
            src = ordered[int(i)]
            target = float(rng.uniform(lo, hi))
            # round the roll so the picture's name is stable; keep the target inside the bin
            roll = round((target - src.rotation_deg) % 360.0, 3)
            target = (src.rotation_deg + roll) % 360.0
            if bin_index(target, bin_deg) != k:
                roll = round((lo + 0.5 * (hi - lo) - src.rotation_deg) % 360.0, 3)
                target = (src.rotation_deg + roll) % 360.0
            plans.append(SyntheticPlan(src, roll, target, k))
    return plans


def synthetic_name(source: str, roll_deg: float) -> str:
    """Name (and relative path) of ``source`` rolled by ``roll_deg``."""
    return f"synthetic/{Path(source).stem}_roll{roll_deg:07.3f}.png"


# --------------------------------------------------------------------------------------------
# bev.json
# --------------------------------------------------------------------------------------------

def _r(x: Any, nd: int = 10) -> Any:
    a = np.asarray(x, np.float64)
    return np.round(a, nd).tolist() if a.ndim else round(float(a), nd)


def image_entry(K: np.ndarray, R: np.ndarray, t: np.ndarray, file: str,
                depth: str | None) -> dict[str, Any]:
    """One ``images`` entry of bev.json (exact keys ``IMAGE_KEYS``)."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    return {"K": _r(K), "R": _r(R), "t": _r(t), "center": _r(-R.T @ t), "file": file,
            "depth": depth}


def validate_bev(data: Mapping[str, Any]) -> None:
    """Raise UserError unless ``data`` follows the bev.json schema (module docstring)."""
    if not isinstance(data, Mapping) or set(data) != {"images", "pairs", "meta"}:
        raise UserError("bev.json must have exactly the keys images, pairs, meta")
    for name, e in data["images"].items():
        if set(e) != set(IMAGE_KEYS):
            raise UserError(f"bev.json image {name!r}: keys {sorted(e)}, expected {list(IMAGE_KEYS)}")
        shapes = {"K": (3, 3), "R": (3, 3), "t": (3,), "center": (3,)}
        for k, shape in shapes.items():
            if np.asarray(e[k], np.float64).shape != shape:
                raise UserError(f"bev.json image {name!r}: {k} is not {shape}")
    for i, p in enumerate(data["pairs"]):
        if set(p) != set(PAIR_KEYS):
            raise UserError(f"bev.json pair {i}: keys {sorted(p)}, expected {list(PAIR_KEYS)}")
        for k in ("image0", "image1"):
            if p[k] not in data["images"]:
                raise UserError(f"bev.json pair {i}: {k} {p[k]!r} is not in images")
        if not 0.0 <= float(p["rotation_deg"]) < 360.0:
            raise UserError(f"bev.json pair {i}: rotation_deg {p['rotation_deg']} not in [0, 360)")
        if not isinstance(p["synthetic"], bool):
            raise UserError(f"bev.json pair {i}: synthetic must be true or false")


def write_bev(path: str | Path, data: Mapping[str, Any]) -> Path:
    """Validate and write bev.json atomically."""
    validate_bev(data)
    return write_json(path, data)


def load_bev(path: str | Path) -> dict[str, Any]:
    """Read and validate ``bev.json`` (a file, or the BEV folder that holds it)."""
    path = Path(path)
    if path.is_dir():
        path = path / BEV_JSON
    if not path.is_file():
        raise UserError(f"{path} does not exist; build it with drkf-sfm bev-build")
    try:
        data = json.loads(path.read_text())
    except ValueError as e:
        raise UserError(f"{path} is not valid JSON: {e}") from None
    validate_bev(data)
    return data


def plot_histogram(counts_real: Sequence[int], counts_synthetic: Sequence[int], bin_deg: float,
                   path: str | Path, title: str = "") -> Path:
    """Stacked bar chart of pairs per rotation bin (real, synthetic)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = np.arange(len(counts_real)) * bin_deg
    fig, ax = plt.subplots(figsize=(9, 3.4), dpi=100)
    ax.bar(edges, counts_real, width=bin_deg * 0.9, align="edge", color="tab:blue", label="real")
    if any(counts_synthetic):
        ax.bar(edges, counts_synthetic, bottom=counts_real, width=bin_deg * 0.9, align="edge",
               color="tab:orange", label="synthetic roll")
    ax.set_xlim(0, 360)
    ax.set_xticks(np.arange(0, 361, 30))
    ax.set_xlabel("relative in-plane rotation [deg]")
    ax.set_ylabel("pairs")
    ax.set_title(title or f"pairs per {bin_deg:g} deg bin", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------
# Build
# --------------------------------------------------------------------------------------------

@dataclass
class BuildOptions:
    """Settings of ``build`` (recorded in ``meta.options``)."""

    gt_features: str = "sift"
    min_dist: float = 20.0
    max_dist: float = 50.0
    bin_deg: float = 10.0
    pairs_per_bin: int = 25
    seed: int = 0
    synthetic_roll: bool = False
    min_covisible: int = DEFAULT_MIN_COVISIBLE
    max_keypoints: int = 4096
    resize_max: int = 1600
    num_neighbors: int = 20
    camera_model: str = DEFAULT_CAMERA_MODEL
    device: str = "auto"


def _sha1(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest() if path.is_file() else ""


def _model_digest(model_dir: Path) -> str:
    return _sha1(model_dir / "images.bin") + _sha1(model_dir / "cameras.bin")


def _undistort(model_dir: Path, image_dir: Path, out_dir: Path) -> pycolmap.Reconstruction:
    """PINHOLE copy of the model and its pictures (skipped when made from the same model)."""
    source = _model_digest(model_dir)
    marker = out_dir / "source.sha1"
    sparse = out_dir / "sparse"
    if marker.is_file() and marker.read_text() == source and (sparse / "images.bin").is_file():
        logger.info("[undistort] already done, skipped")
        return pycolmap.Reconstruction(str(sparse))
    shutil.rmtree(out_dir, ignore_errors=True)
    out_dir.mkdir(parents=True)
    logger.info("[undistort] pictures -> PINHOLE (pycolmap.undistort_images)")
    from ..sfm.database import set_colmap_verbosity
    set_colmap_verbosity(False)
    pycolmap.undistort_images(str(out_dir), str(model_dir), str(image_dir), num_threads=2)
    for junk in ("stereo", "run-colmap-geometric.sh", "run-colmap-photometric.sh"):
        p = out_dir / junk
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    marker.write_text(source)
    return pycolmap.Reconstruction(str(sparse))


def _sfm_georegistration(sfm_dir: Path) -> dict[str, Any]:
    try:
        report = json.loads((sfm_dir / "report.json").read_text())
    except (OSError, ValueError):
        raise UserError(f"{sfm_dir}/report.json is missing or unreadable; the reconstruction "
                        "did not finish") from None
    geo = report.get("georegistration") or {}
    if not geo.get("registered"):
        raise UserError("the reconstruction is not geo-registered "
                        f"({geo.get('reason') or 'no GPS'}): distances would not be metres")
    return geo


def _points_of(rec: pycolmap.Reconstruction, view: View) -> np.ndarray:
    ids = sorted(view.point_ids)
    return np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)


def build(image_dir: str | Path, output: str | Path, options: BuildOptions | None = None,
          sfm_dir: str | Path | None = None, reconstruct: Callable[..., Any] | None = None,
          plot: bool = True, overwrite_sfm: bool = False) -> dict[str, Any]:
    """Build a DiverseBEV set from a GPS-tagged survey; returns the bev.json content.

    ``sfm_dir`` (default ``OUTPUT/sfm``) is where the reconstruction is made or resumed; pass an
    existing one to share it between builds; ``overwrite_sfm`` redoes it from scratch (as
    ``reconstruct --overwrite``). ``reconstruct`` replaces ``drkf_sfm.sfm.reconstruct.main``
    (tests).
    """
    o = options or BuildOptions()
    num_bins(o.bin_deg)  # validates
    if o.min_dist > o.max_dist:
        raise UserError(f"--min-dist ({o.min_dist}) is larger than --max-dist ({o.max_dist})")
    image_dir, output = Path(image_dir), Path(output)
    if not image_dir.is_dir():
        raise UserError(f"the image folder {image_dir} does not exist")
    output.mkdir(parents=True, exist_ok=True)
    sfm_dir = Path(sfm_dir) if sfm_dir else output / "sfm"
    t0 = time.perf_counter()

    if reconstruct is None:
        from ..sfm.reconstruct import main as reconstruct
    logger.info("[bev] reconstruction with GPS priors (%s features) in %s", o.gt_features, sfm_dir)
    rec = reconstruct(image_dir, sfm_dir, features=o.gt_features, pairs="gps",
                      num_neighbors=o.num_neighbors, max_keypoints=o.max_keypoints,
                      resize_max=o.resize_max, device=o.device, use_priors=True,
                      camera_model=o.camera_model, overwrite=overwrite_sfm)
    if rec is None:
        raise UserError(f"the reconstruction in {sfm_dir} failed; see its report.json")
    geo = _sfm_georegistration(sfm_dir)
    und = _undistort(sfm_dir / "sparse" / "0", image_dir, output / "undistorted")
    views = views_from_reconstruction(und)
    if len(views) < 2:
        raise UserError(f"only {len(views)} registered image(s); need at least 2")

    # real images: camera, undistorted picture, sparse depth
    images: dict[str, dict] = {}
    for name, v in sorted(views.items()):
        depth_rel = f"depth/{name}.npz"  # full name: a.jpg and a.png never collide
        save_depth(output / depth_rel, sparse_depth(v.K, v.R, v.t, v.width, v.height,
                                                    _points_of(und, v)))
        images[name] = image_entry(v.K, v.R, v.t, f"undistorted/images/{name}", depth_rel)

    candidates = candidate_pairs(views, o.min_dist, o.max_dist, o.min_covisible)
    selected = sample_pairs(candidates, o.bin_deg, o.pairs_per_bin, o.seed)
    pairs = [{"image0": c.image0, "image1": c.image1, "rotation_deg": c.rotation_deg,
              "distance_m": c.distance_m, "synthetic": False} for c in selected]
    covisible = [c.covisible for c in selected]
    synthetic_meta: dict[str, dict] = {}
    if o.synthetic_roll:
        # rolled pictures are named by source and roll only: drop them when the model changed
        stamp, digest = output / "synthetic" / "source.sha1", _model_digest(sfm_dir / "sparse" / "0")
        if not (stamp.is_file() and stamp.read_text() == digest):
            shutil.rmtree(output / "synthetic", ignore_errors=True)
            stamp.parent.mkdir(parents=True)
            stamp.write_text(digest)
        plans = plan_synthetic(candidates, selected, o.bin_deg, o.pairs_per_bin, o.seed)
        logger.info("[bev] %d synthetic-roll pairs to fill the bins", len(plans))
        for plan in plans:
            src = views[plan.source.image1]
            name = synthetic_name(src.name, plan.roll_deg)
            if name not in images:
                K2, R2, t2, size, A = roll_camera(src.K, src.R, src.t, src.width, src.height,
                                                  plan.roll_deg)
                path = output / name
                if not path.is_file():  # the name encodes source and roll: same picture
                    from ..features.images import read_image
                    img = read_image(output / images[src.name]["file"])
                    path.parent.mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(path), roll_image(img, A, size))
                depth_rel = f"depth/{name}.npz"  # full name: a.jpg and a.png never collide
                save_depth(output / depth_rel,
                           sparse_depth(K2, R2, t2, size[0], size[1], _points_of(und, src)))
                images[name] = image_entry(K2, R2, t2, name, depth_rel)
                synthetic_meta[name] = {"source": src.name, "roll_deg": plan.roll_deg}
            v0 = views[plan.source.image0]
            angle = inplane_angle_deg(v0.R, np.asarray(images[name]["R"]))
            pairs.append({"image0": v0.name, "image1": name, "rotation_deg": angle,
                          "distance_m": plan.source.distance_m, "synthetic": True})
            covisible.append(plan.source.covisible)

    nb = num_bins(o.bin_deg)
    real_counts, synth_counts = [0] * nb, [0] * nb
    for p in pairs:
        (synth_counts if p["synthetic"] else real_counts)[bin_index(p["rotation_deg"], o.bin_deg)] += 1
    cand_counts = [len(b) for b in bin_candidates(candidates, o.bin_deg)]
    label = [bin_label(k, o.bin_deg) for k in range(nb)]
    meta = {
        "format_version": FORMAT_VERSION,
        "source_images": str(image_dir.resolve()),
        "sfm": str(sfm_dir.resolve()),
        "origin": geo.get("origin"),
        "crs": geo.get("crs"),
        "gps_residuals_m": geo.get("residuals"),
        "options": asdict(o),
        "num_registered_images": len(views),
        "num_candidates": len(candidates),
        "num_pairs": len(pairs),
        "num_synthetic_pairs": sum(p["synthetic"] for p in pairs),
        "counts_per_bin": {label[k]: real_counts[k] + synth_counts[k] for k in range(nb)},
        "real_counts_per_bin": dict(zip(label, real_counts)),
        "synthetic_counts_per_bin": dict(zip(label, synth_counts)),
        "candidate_counts_per_bin": dict(zip(label, cand_counts)),
        "pair_covisible_points": covisible,
        "synthetic_images": synthetic_meta,
        "conventions": {
            "pose": "R, t = cam_from_world (x_cam = R X + t), local ENU metres around origin",
            "pixels": "top-left pixel centre at (0, 0) (K's cx, cy = COLMAP's minus 0.5)",
            "camera": "PINHOLE; pictures undistorted by pycolmap.undistort_images",
            "depth": "float32 (H, W) metres, z in camera frame, 0 = unknown; npz key 'depth'; "
                     "z-buffer of the 3D points the image observes",
            "rotation_deg": "atan2(M10 - M01, M00 + M11) of M = upper-left 2x2 of R1 R0^T, in [0, 360)",
            "bins": f"bin k = [k*{o.bin_deg:g}, (k+1)*{o.bin_deg:g}) degrees, keyed by lower edge",
            "paths": "relative to the folder of bev.json",
        },
        "build_time_s": None,
    }
    data = {"images": images, "pairs": pairs, "meta": meta}
    meta["build_time_s"] = round(time.perf_counter() - t0, 1)
    write_bev(output / BEV_JSON, data)
    if plot:
        plot_histogram(real_counts, synth_counts, o.bin_deg, output / HISTOGRAM_PNG,
                       f"{len(pairs)} pairs ({meta['num_synthetic_pairs']} synthetic) from "
                       f"{len(views)} images, {o.min_dist:g}-{o.max_dist:g} m")
    logger.info("[bev] %d pairs (%d synthetic) from %d candidates -> %s", len(pairs),
                meta["num_synthetic_pairs"], len(candidates), output / BEV_JSON)
    return data


# --------------------------------------------------------------------------------------------
# Evaluate
# --------------------------------------------------------------------------------------------

RESULTS_JSON = "results.json"


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)


def _file_digest(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest()[:12]


class FeatureCache:
    """Features of one method, per picture: computed once, kept as .npz under ``folder``.

    Files are keyed by image name and a digest of the picture's bytes, so one cache folder can
    serve several BEV builds (the rolled build shares its real pictures with the default one)
    and two surveys with the same file names never mix.
    """

    def __init__(self, extractor: Callable[[np.ndarray], dict], folder: Path, root: Path,
                 keep: int = 32):
        self.extractor, self.folder, self.root, self.keep = extractor, folder, root, keep
        self.memory: dict[str, dict[str, np.ndarray]] = {}
        self.digests: dict[str, str] = {}
        self.times: list[float] = []
        folder.mkdir(parents=True, exist_ok=True)

    def key(self, name: str, file: str) -> str:
        """Cache key of a picture: its name and content digest."""
        if name not in self.digests:
            self.digests[name] = f"{_safe(name)}-{_file_digest(self.root / file)}"
        return self.digests[name]

    def __call__(self, name: str, file: str) -> dict[str, np.ndarray]:
        if name in self.memory:
            return self.memory[name]
        path = self.folder / (self.key(name, file) + ".npz")
        if path.is_file():
            with np.load(path) as f:
                feats = {k: f[k] for k in ("keypoints", "descriptors")}
        else:
            from ..features.images import read_image
            img = read_image(self.root / file)
            t0 = time.perf_counter()
            out = self.extractor(img)
            self.times.append(time.perf_counter() - t0)
            kp = np.asarray(out["keypoints"], np.float32).reshape(-1, 2)
            desc = np.asarray(out["descriptors"], np.float32).reshape(len(kp), -1)
            feats = {"keypoints": kp, "descriptors": desc}
            # two runs of one method may extract the same picture at once: atomic_path's temp
            # name is per process
            with atomic_path(path, ".npz") as tmp:
                np.savez(tmp, **feats)
        if len(self.memory) >= self.keep:  # image0s recur in runs of pairs; keep a few
            self.memory.pop(next(iter(self.memory)))
        self.memory[name] = feats
        return feats


class PairCache:
    """Per-pair records of one method, appended to ``folder/pairs.jsonl`` as they are scored.

    A stopped evaluation resumes where it was, and a pair seen in another build (the real
    pairs of a ``--synthetic-roll`` build are those of the default one) is not scored again.
    The key covers what the record depends on: both pictures' feature keys, both cameras, the
    depth map of the first and the evaluation settings.
    """

    def __init__(self, folder: Path, settings: Mapping[str, Any]):
        self.path = folder / "pairs.jsonl"
        self.settings = json.dumps(settings, sort_keys=True)
        self.records: dict[str, dict[str, Any]] = {}
        if self.path.is_file():
            for line in self.path.read_text().splitlines():
                try:
                    entry = json.loads(line)
                    self.records[entry["key"]] = entry["record"]
                except (ValueError, KeyError, TypeError):
                    continue  # a line cut short by an interruption
        folder.mkdir(parents=True, exist_ok=True)

    def key(self, feat0: str, feat1: str, cam0: Mapping[str, Any], cam1: Mapping[str, Any],
            depth0: str | None) -> str:
        cams = [{k: cam[k] for k in ("K", "R", "t")} for cam in (cam0, cam1)]
        blob = json.dumps([feat0, feat1, cams, depth0, self.settings], sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()

    def get(self, key: str) -> dict[str, Any] | None:
        return self.records.get(key)

    def put(self, key: str, record: Mapping[str, Any]) -> None:
        self.records[key] = dict(record)
        with open(self.path, "a") as f:
            f.write(json.dumps({"key": key, "record": record}) + "\n")


def _read_results(path: Path, bev_digest: str, announce: bool = False) -> dict[str, Any]:
    """The methods of ``path`` that were scored on the bev.json whose digest is ``bev_digest``."""
    try:
        results: dict[str, Any] = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    stale = [m for m, e in results.items() if e.get("bev_sha1") != bev_digest]
    if stale and announce:
        print(f"dropping results of {', '.join(stale)} from {path}: made on another bev.json")
    return {m: e for m, e in results.items() if m not in stale}


def _finite(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 6)


def summarize(records: Sequence[Mapping[str, Any]], bin_deg: float,
              thresholds_deg: Sequence[float] = pose.THRESHOLDS_DEG,
              thresholds_m: Sequence[float] = pose.THRESHOLDS_M) -> dict[str, Any]:
    """mAA overall, per bin and per source (real / synthetic) of per-pair records.

    A record has ``err_rot`` / ``err_trans`` (None = failed = inf), ``rotation_deg``,
    ``synthetic``, ``n_matches``, ``n_inliers``.
    """
    def errs(rs):
        f = lambda v: float("inf") if v is None else float(v)  # noqa: E731
        return [f(r["err_rot"]) for r in rs], [f(r["err_trans"]) for r in rs]

    er, et = errs(records)
    out: dict[str, Any] = pose.pose_maa(er, et, thresholds_deg, thresholds_m)
    curves = pose.pose_accuracy(er, et, thresholds_deg, thresholds_m)
    out["curves"] = {k: [round(float(v), 6) for v in c] for k, c in curves.items()}
    out["thresholds_deg"] = list(thresholds_deg)
    out["thresholds_m"] = list(thresholds_m)
    out["failed"] = sum(r["err_rot"] is None for r in records)
    out["mean_matches"] = float(np.mean([r["n_matches"] for r in records])) if records else 0.0
    out["mean_inliers"] = float(np.mean([r["n_inliers"] for r in records])) if records else 0.0
    prec = [r["match_precision"] for r in records if r.get("match_precision") is not None]
    out["mean_match_precision"] = float(np.mean(prec)) if prec else None
    per_bin = {}
    for k in range(num_bins(bin_deg)):
        rs = [r for r in records if bin_index(r["rotation_deg"], bin_deg) == k]
        if rs:
            per_bin[bin_label(k, bin_deg)] = pose.pose_maa(*errs(rs), thresholds_deg, thresholds_m)
    out["per_bin"] = per_bin
    by_source = {}
    for key, flag in (("real", False), ("synthetic", True)):
        rs = [r for r in records if bool(r["synthetic"]) == flag]
        if rs:
            by_source[key] = pose.pose_maa(*errs(rs), thresholds_deg, thresholds_m)
    out["by_source"] = by_source
    return out


def matched_keypoints(f0: Mapping[str, np.ndarray], f1: Mapping[str, np.ndarray], m0: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) float64 keypoints of image 0 and image 1 for the matches ``m0`` (-1 = none)."""
    valid = np.flatnonzero(m0 >= 0)
    return (f0["keypoints"][valid].astype(np.float64),
            f1["keypoints"][m0[valid]].astype(np.float64))


def match_reprojection(kp0: np.ndarray, kp1: np.ndarray, depth0: np.ndarray | None,
                       cam0: Mapping[str, Any], cam1: Mapping[str, Any]) -> np.ndarray:
    """``reprojection_errors`` of matched keypoints, all NaN when image 0 has no depth map."""
    if depth0 is None:
        return np.full(len(kp0), np.nan)
    return reprojection_errors(kp0, kp1, depth0, cam0, cam1)


def evaluate_pair(f0: Mapping[str, np.ndarray], f1: Mapping[str, np.ndarray], m0: np.ndarray,
                  cam0: Mapping[str, Any], cam1: Mapping[str, Any], size0: tuple[int, int],
                  size1: tuple[int, int], depth0: np.ndarray | None = None
                  ) -> tuple[dict[str, Any], np.ndarray]:
    """Pose errors of one matched pair, and the per-match reprojection errors (NaN = no depth)."""
    kp0, kp1 = matched_keypoints(f0, f1, m0)
    R_gt, t_gt = pose.relative_pose(cam0["R"], cam0["t"], cam1["R"], cam1["t"])
    est = pose.estimate_relative_pose(kp0, kp1, np.asarray(cam0["K"]), np.asarray(cam1["K"]),
                                      size0, size1)
    e_rot, e_trans = pose.pose_errors(R_gt, t_gt, est)
    reproj = match_reprojection(kp0, kp1, depth0, cam0, cam1)
    checked = np.isfinite(reproj)
    rec = {"n_keypoints": [len(f0["keypoints"]), len(f1["keypoints"])],
           "n_matches": int(len(kp0)),
           "n_inliers": int(est.inliers.sum()) if est is not None else 0,
           "err_rot": _finite(e_rot), "err_trans": _finite(e_trans),
           "n_depth_checked": int(checked.sum()),
           "match_precision": (round(float((reproj[checked] <= CORRECT_PX).mean()), 6)
                               if checked.any() else None)}
    return rec, reproj


def draw_matches(img0: np.ndarray, img1: np.ndarray, kp0: np.ndarray, kp1: np.ndarray,
                 reproj: np.ndarray, path: str | Path, title: str = "",
                 max_width: int = 1800) -> Path:
    """Side-by-side picture: correct matches green, wrong red, no depth not drawn."""
    h = max(img0.shape[0], img1.shape[0])
    canvas = np.zeros((h, img0.shape[1] + img1.shape[1], 3), np.uint8)
    canvas[:img0.shape[0], :img0.shape[1]] = cv2.cvtColor(img0, cv2.COLOR_GRAY2BGR)
    canvas[:img1.shape[0], img0.shape[1]:] = cv2.cvtColor(img1, cv2.COLOR_GRAY2BGR)
    scale = min(1.0, max_width / canvas.shape[1])
    canvas = cv2.resize(canvas, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    off = img0.shape[1]
    for (a, b), e in zip(zip(kp0, kp1), reproj):
        if not np.isfinite(e):
            continue
        color = (0, 200, 0) if e <= CORRECT_PX else (0, 0, 230)
        p0 = tuple(int(round(v * scale)) for v in a)
        p1 = (int(round((b[0] + off) * scale)), int(round(b[1] * scale)))
        cv2.line(canvas, p0, p1, color, 1, cv2.LINE_AA)
    if title:
        cv2.putText(canvas, title, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), canvas, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return path


def picture_pairs(pairs: Sequence[Mapping[str, Any]], count: int = 4) -> list[int]:
    """Indices of up to ``count`` pairs whose angles are closest to 0, 360/count, ... degrees."""
    picked: list[int] = []
    for k in range(count):
        target = k * 360.0 / max(count, 1)
        def gap(i: int) -> tuple[float, int]:
            d = abs(pairs[i]["rotation_deg"] - target)
            return min(d, 360 - d), i

        order = sorted(range(len(pairs)), key=gap)
        for i in order:
            if i not in picked:
                picked.append(i)
                break
    return picked


def plot_curves(results: Mapping[str, Mapping[str, Any]], path: str | Path) -> Path:
    """Accuracy vs threshold (rotation, translation, both) per method; and mAA per bin."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(18, 3.8))
    panels = (("rot", "thresholds_deg", "rotation error threshold [deg]"),
              ("trans", "thresholds_m", "translation error threshold [m]"),
              ("both", "thresholds_deg", "rotation [deg] and translation [m] threshold"))
    for ax, (key, tkey, xlabel) in zip(axes, panels):
        for m, e in results.items():
            ax.plot(e[tkey], e["curves"][key], marker="o", ms=3,
                    label=f"{m} (mAA {e['maa_' + key]:.3f})")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("accuracy")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes[3]
    for m, e in results.items():
        labels = sorted(e["per_bin"], key=float)
        ax.plot([float(b) for b in labels], [e["per_bin"][b]["maa_both"] for b in labels],
                marker="o", ms=3, label=m)
    ax.set_xlabel("rotation bin [deg]")
    ax.set_ylabel("mAA (both)")
    ax.set_xlim(0, 360)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def evaluate(bev: str | Path, methods: Any = ("sift",), output: str | Path = "outputs/bev_eval",
             max_keypoints: int = 4096, device: str = "auto", max_pairs: int | None = None,
             num_pictures: int = 4, matcher: Callable | None = None, progress: bool = True,
             plot: bool = True, cache_dir: str | Path | None = None) -> dict[str, Any]:
    """Score relative pose on the pairs of ``bev`` (folder or bev.json) for each method.

    ``methods``: comma-separated names / a list for ``get_extractor``, or (name, callable)
    pairs. Unavailable optional methods are skipped with a one-line notice. Writes
    ``results.json`` ({METHOD: summary}; merged with earlier methods in the same folder),
    ``pairs-METHOD.json``, ``curves.png`` and ``matches/METHOD/*.jpg``; returns the results.
    Features and per-pair records are cached under ``cache_dir`` (default ``output/cache``),
    so an interrupted run resumes and builds that share pictures share the work.
    """
    from tqdm import tqdm

    from .evaluate import default_matcher, match_pair, resolve_methods

    bev_path = Path(bev)
    root = bev_path if bev_path.is_dir() else bev_path.parent
    data = load_bev(bev_path)
    pairs = data["pairs"][:max_pairs] if max_pairs else data["pairs"]
    if not pairs:
        raise UserError(f"{root / BEV_JSON} has no pairs")
    bin_deg = float(data["meta"]["options"]["bin_deg"])
    images = data["images"]
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    matcher = matcher or default_matcher()
    resolved, skipped = resolve_methods(methods, max_keypoints, device)
    bev_digest = hashlib.sha1((root / BEV_JSON).read_bytes()).hexdigest()[:12]
    results_path = output / RESULTS_JSON
    results = _read_results(results_path, bev_digest, announce=True)
    pictures = set(picture_pairs(pairs, num_pictures))
    sizes: dict[str, tuple[int, int]] = {}
    cache_root = Path(cache_dir) if cache_dir is not None else output / "cache"
    settings = {"max_keypoints": max_keypoints, "matcher": "mutual_nn",
                "ransac": "pycolmap.estimate_essential_matrix, "
                          f"{pose.RANSAC_MAX_ERROR_PX} px, seed {pose.RANSAC_SEED}",
                "correct_px": CORRECT_PX, "depth_radius_px": DEPTH_RADIUS_PX}
    # a custom matcher gives other records: keep them apart from the default's
    record_settings = {**settings, "matcher_fn": getattr(matcher, "__qualname__", repr(matcher)),
                       "min_matches": pose.MIN_MATCHES}

    def size_of(name: str) -> tuple[int, int]:
        if name not in sizes:
            from PIL import Image  # reads the header only
            with Image.open(root / images[name]["file"]) as im:
                sizes[name] = im.size
        return sizes[name]

    for name, extractor in resolved:
        # keyed by what the extractor computes: a retrained model gets a fresh cache
        fingerprint = getattr(extractor, "fingerprint", f"{name}-n{max_keypoints}")
        cache = FeatureCache(extractor, cache_root / _safe(fingerprint), root)
        scored = PairCache(cache_root / _safe(fingerprint), record_settings)
        records, reused = [], 0
        bar = tqdm(pairs, desc=f"{name:>12s}", unit="pair", disable=not progress)
        for i, p in enumerate(bar):
            c0, c1 = images[p["image0"]], images[p["image1"]]
            depth_file = root / c0["depth"] if c0.get("depth") else None
            key = scored.key(cache.key(p["image0"], c0["file"]), cache.key(p["image1"], c1["file"]),
                             c0, c1, _file_digest(depth_file) if depth_file else None)
            rec = scored.get(key)
            picture = plot and i in pictures
            if rec is None or picture:
                f0, f1 = cache(p["image0"], c0["file"]), cache(p["image1"], c1["file"])
                m0 = match_pair(f0, f1, matcher)
                depth0 = load_depth(depth_file) if depth_file else None
            if rec is None:
                rec, reproj = evaluate_pair(f0, f1, m0, c0, c1, size_of(p["image0"]),
                                            size_of(p["image1"]), depth0)
                scored.put(key, rec)
            else:
                reused += 1
                if picture:
                    reproj = match_reprojection(*matched_keypoints(f0, f1, m0), depth0, c0, c1)
            rec = {"image0": p["image0"], "image1": p["image1"], "rotation_deg": p["rotation_deg"],
                   "distance_m": p["distance_m"], "synthetic": p["synthetic"], **rec}
            records.append(rec)
            if picture:
                from ..features.images import read_image
                err = (f"{rec['err_rot']:.2f} deg" if rec["err_rot"] is not None else "failed")
                draw_matches(read_image(root / c0["file"]), read_image(root / c1["file"]),
                             *matched_keypoints(f0, f1, m0), reproj,
                             output / "matches" / _safe(name)
                             / f"{i:04d}_{p['rotation_deg']:05.1f}deg.jpg",
                             f"{name}: {p['rotation_deg']:.1f} deg, {rec['n_matches']} matches, "
                             f"rotation error {err}")
        bar.close()
        entry = summarize(records, bin_deg)
        entry.update({
            "time_per_image_s": round(float(np.mean(cache.times)), 4) if cache.times else None,
            "bev": str(root / BEV_JSON), "bev_sha1": bev_digest, "features": fingerprint,
            "settings": {**settings, "max_pairs": max_pairs},
            "pairs_reused_from_cache": reused,
        })
        write_json(output / f"pairs-{_safe(name)}.json", records, indent=0)
        # after every method, so a long run that is stopped keeps what it finished; read again
        # first, so another bev-eval writing into the same folder meanwhile keeps its methods
        results = _read_results(results_path, bev_digest)
        results[name] = entry
        write_json(results_path, results)
    if skipped:
        write_json(output / "skipped.json", skipped)
    if plot and results:
        plot_curves(results, output / "curves.png")
    return results


def markdown_table(results: Mapping[str, Mapping[str, Any]]) -> str:
    """| method | maa_rot | maa_trans | maa_both | pairs | failed | matches | inliers |"""
    rows = ["| method | mAA rot | mAA trans | mAA both | pairs | failed | matches | inliers |",
            "|---|---|---|---|---|---|---|---|"]
    for m, e in results.items():
        rows.append(f"| {m} | {e['maa_rot']:.3f} | {e['maa_trans']:.3f} | {e['maa_both']:.3f} | "
                    f"{e['n_pairs']} | {e['failed']} | {e['mean_matches']:.0f} | "
                    f"{e['mean_inliers']:.0f} |")
    return "\n".join(rows)


def counts_table(meta: Mapping[str, Any]) -> str:
    """One markdown row of pairs per bin (real + synthetic)."""
    real, syn = meta["real_counts_per_bin"], meta["synthetic_counts_per_bin"]
    head = "| bin [deg] | " + " | ".join(real) + " |"
    sep = "|---|" + "---|" * len(real)
    r1 = "| real | " + " | ".join(str(real[k]) for k in real) + " |"
    r2 = "| synthetic | " + " | ".join(str(syn[k]) for k in real) + " |"
    return "\n".join([head, sep, r1, r2])
