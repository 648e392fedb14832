"""The ``bev.json`` schema: one entry per image, the sampled pairs and the build's metadata.

::

    {"images": {NAME: {"K": 3x3, "R": 3x3, "t": [3], "center": [3], "file": str, "depth": str|null}},
     "pairs": [{"image0", "image1", "rotation_deg", "distance_m", "synthetic"}],
     "meta": {"origin", "options", "counts_per_bin", ...}}

``R``, ``t`` are ``cam_from_world`` in the local ENU frame of ``meta.origin`` (metres, x east,
y north, z up); ``center = -R^T t``. ``K`` is the PINHOLE matrix of the *undistorted* picture
``file``: the model's lens distortion is removed by ``pycolmap.undistort_images`` rather than
ignored, so the pinhole model is exact. ``depth`` is a sparse depth map (``geometry.load_depth``).
``rotation_deg`` is ``geometry.inplane_angle_deg`` of the pair; synthetic (rolled) pictures get
their own ``images`` entry and their pairs ``synthetic: true``. Paths are relative to the
folder of ``bev.json``. Conventions in full: ``geometry`` and ``sampling``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ...atomic import write_json
from ...errors import UserError

BEV_JSON = "bev.json"
IMAGE_KEYS = ("K", "R", "t", "center", "file", "depth")
PAIR_KEYS = ("image0", "image1", "rotation_deg", "distance_m", "synthetic")
FORMAT_VERSION = 1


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
