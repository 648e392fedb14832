"""Ground truth of a simulated survey (``truth.json``) and pose errors of a model against it.

``truth.json``: ``origin`` (lat, lon, alt of the ENU origin, WGS84), ``camera`` (COLMAP model,
size, params, K), ``altitude_m`` (flying height above the mean ground), and per image ``name``,
``R`` (3x3 world-to-camera, ENU), ``t`` (x_cam = R x + t), ``centre_enu``, ``centre_wgs84``
(the true position) and ``gps`` (what the EXIF says: the truth plus the simulated GPS error).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UserError

TRUTH_FILE = "truth.json"


@dataclass
class Truth:
    names: list[str]
    R: np.ndarray        # (N, 3, 3) world-to-camera
    centres: np.ndarray  # (N, 3) ENU metres
    camera: dict
    origin: tuple[float, float, float]
    altitude_m: float
    meta: dict

    @property
    def t(self) -> np.ndarray:
        return -np.einsum("nij,nj->ni", self.R, self.centres)

    @classmethod
    def load(cls, path: str | Path) -> "Truth":
        path = Path(path)
        if path.is_dir():
            path = path / TRUTH_FILE
        try:
            d = json.loads(path.read_text())
        except OSError as e:
            raise UserError(f"cannot read the ground truth {path}: {e.strerror}") from None
        imgs = d["images"]
        return cls([i["name"] for i in imgs], np.array([i["R"] for i in imgs], np.float64),
                   np.array([i["centre_enu"] for i in imgs], np.float64), d["camera"],
                   tuple(d["origin"]), float(d["altitude_m"]),
                   {k: v for k, v in d.items() if k != "images"})

    def index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.names)}


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t (Umeyama 1991) of (N, 3) point sets."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1
    rot = u @ sign @ vt
    var = (a ** 2).sum() / len(src)
    s = float(np.trace(np.diag(d) @ sign) / var) if var > 0 else 1.0
    return s, rot, mu_d - s * rot @ mu_s


def _stats(v: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(v)), "mean": float(np.mean(v)),
            "p90": float(np.percentile(v, 90)), "max": float(np.max(v))}


def pose_errors(model: Any, truth: "Truth | str | Path") -> dict[str, Any]:
    """Errors of a reconstruction (``pycolmap.Reconstruction`` or model folder) against the
    truth, after the least-squares Sim3 that best aligns its camera centres to the true ones
    (so the figures measure shape, not geo-registration): position error (m, and as a
    fraction of the flying height) and rotation error (deg) per registered image."""
    import pycolmap

    truth = truth if isinstance(truth, Truth) else Truth.load(truth)
    rec = model if isinstance(model, pycolmap.Reconstruction) else pycolmap.Reconstruction(str(model))
    idx = truth.index()
    names, centres, rots = [], [], []
    for image in rec.images.values():
        if not image.has_pose or image.name not in idx:
            continue
        pose = image.cam_from_world()
        names.append(image.name)
        centres.append(image.projection_center())
        rots.append(pose.rotation.matrix())
    out: dict[str, Any] = {"registered": len(names), "total": len(truth.names),
                           "altitude_m": truth.altitude_m}
    if len(names) < 3:
        out["error"] = "fewer than 3 registered images: no alignment"
        return out
    rows = [idx[n] for n in names]
    c_true, r_true = truth.centres[rows], truth.R[rows]
    s, rot, trans = umeyama(np.array(centres), c_true)
    c_aligned = (s * (rot @ np.array(centres).T)).T + trans
    pos = np.linalg.norm(c_aligned - c_true, axis=1)
    # model cam_from_world R_m maps model frame -> camera; in the truth frame it is R_m rot^T
    r_aligned = np.einsum("nij,kj->nik", np.array(rots), rot)
    rel = np.einsum("nij,nkj->nik", r_aligned, r_true)
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    ang = np.degrees(np.arccos(cos))
    out.update({"position_m": _stats(pos), "rotation_deg": _stats(ang),
                "position_rel_altitude": {"median": float(np.median(pos) / truth.altitude_m),
                                          "max": float(pos.max() / truth.altitude_m)},
                "sim3_scale": s})
    return out
