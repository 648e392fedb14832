"""Relative pose from matches, pose errors and the pose mAA of the DiverseBEV protocol.

Conventions (those of COLMAP): a camera is ``(K, R, t)`` with ``x_cam = R @ X_world + t``;
the relative pose of a pair is ``cam1_from_cam0 = (R1 R0^T, t1 - R1 R0^T t0)``. Pixel
coordinates put the centre of the top-left pixel at (0, 0), the extractors' convention;
K is stored in the same convention (see ``bev.py``), so keypoints are used as they come.

Errors (as the 2022 Image Matching Challenge):

- rotation error: the angle (degrees) of ``R_est R_gt^T``, i.e. of the relative quaternion;
- translation error: the estimated unit direction is scaled by the ground-truth baseline
  ``|t_gt|`` (metres) and compared with ``t_gt``: ``| t_gt - |t_gt| t_est / |t_est| |`` (metres);
- a pair whose estimation failed gets ``inf`` for both.

mAA: the accuracy at a threshold is the fraction of pairs with error strictly below it; the
mAA is the mean accuracy over ``THRESHOLDS_DEG`` = 1..10 degrees (rotation) and
``THRESHOLDS_M`` = 1..10 metres (translation). For "both" the k-th rotation and k-th
translation thresholds are applied together, as in IMC 2022. Every pair weighs the same.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import pycolmap

THRESHOLDS_DEG: tuple[float, ...] = tuple(float(t) for t in range(1, 11))
THRESHOLDS_M: tuple[float, ...] = tuple(float(t) for t in range(1, 11))

# RANSAC inlier threshold on the (tangent) Sampson error, in pixels; seeded for repeatability.
RANSAC_MAX_ERROR_PX = 1.0
RANSAC_SEED = 0
# Fewer matches than this cannot give an essential matrix worth scoring (5-point + margin).
MIN_MATCHES = 8


def relative_pose(R0: np.ndarray, t0: np.ndarray, R1: np.ndarray, t1: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """``cam1_from_cam0`` (R (3, 3), t (3,)) of two world-to-camera poses."""
    R0, R1 = np.asarray(R0, np.float64), np.asarray(R1, np.float64)
    R = R1 @ R0.T
    return R, np.asarray(t1, np.float64) - R @ np.asarray(t0, np.float64)


def rotation_error_deg(R_gt: np.ndarray, R_est: np.ndarray) -> float:
    """Angle in degrees of ``R_est R_gt^T`` (the relative-quaternion angle), in [0, 180]."""
    dR = np.asarray(R_est, np.float64) @ np.asarray(R_gt, np.float64).T
    cos = np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def translation_error_m(t_gt: np.ndarray, t_est: np.ndarray) -> float:
    """Metres between ``t_gt`` and the estimated direction scaled by ``|t_gt|`` (IMC 2022)."""
    t_gt, t_est = np.asarray(t_gt, np.float64), np.asarray(t_est, np.float64)
    n = np.linalg.norm(t_est)
    if not np.isfinite(n) or n < 1e-12:
        return float("inf")
    return float(np.linalg.norm(t_gt - np.linalg.norm(t_gt) * t_est / n))


def _camera(K: np.ndarray, width: int, height: int) -> pycolmap.Camera:
    K = np.asarray(K, np.float64)
    # The pixel-centre convention does not matter here as long as K and the keypoints share it.
    return pycolmap.Camera(model="PINHOLE", width=int(width), height=int(height),
                           params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


@dataclass
class PoseEstimate:
    """``cam1_from_cam0`` from RANSAC: R (3, 3), unit t (3,), inlier mask over the matches."""

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray


def estimate_relative_pose(kp0: np.ndarray, kp1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                           size0: tuple[int, int] = (0, 0), size1: tuple[int, int] = (0, 0),
                           max_error_px: float = RANSAC_MAX_ERROR_PX, seed: int = RANSAC_SEED,
                           min_matches: int = MIN_MATCHES) -> PoseEstimate | None:
    """Essential-matrix LO-RANSAC (pycolmap) on matched keypoints (M, 2) with known K.

    ``size0``/``size1`` are (width, height); ``max_error_px`` is the inlier threshold in pixels.
    Returns None when there are too few matches or RANSAC finds no model.
    """
    kp0 = np.asarray(kp0, np.float64).reshape(-1, 2)
    kp1 = np.asarray(kp1, np.float64).reshape(-1, 2)
    if len(kp0) < min_matches:
        return None
    cam0 = _camera(K0, *(size0 if size0[0] else (2 * K0[0][2], 2 * K0[1][2])))
    cam1 = _camera(K1, *(size1 if size1[0] else (2 * K1[0][2], 2 * K1[1][2])))
    opts = pycolmap.RANSACOptions(max_error=float(max_error_px))
    opts.random_seed = int(seed)
    try:
        res = pycolmap.estimate_essential_matrix(kp0, kp1, cam0, cam1, opts)
    except (ValueError, RuntimeError):
        return None
    if not res or res.get("cam2_from_cam1") is None:
        return None
    T = res["cam2_from_cam1"]
    return PoseEstimate(np.asarray(T.rotation.matrix(), np.float64),
                        np.asarray(T.translation, np.float64),
                        np.asarray(res["inlier_mask"], bool).reshape(-1))


def pose_errors(R_gt: np.ndarray, t_gt: np.ndarray, est: PoseEstimate | None
                ) -> tuple[float, float]:
    """(rotation error deg, translation error m); (inf, inf) for a failed estimate."""
    if est is None:
        return float("inf"), float("inf")
    return rotation_error_deg(R_gt, est.R), translation_error_m(t_gt, est.t)


def accuracy_curve(errors: Iterable[float], thresholds: Sequence[float]) -> np.ndarray:
    """Fraction of ``errors`` strictly below each threshold (T,); zeros for no errors."""
    e = np.asarray(list(errors), np.float64)
    if e.size == 0:
        return np.zeros(len(thresholds))
    return np.array([(e < t).mean() for t in thresholds])


def pose_accuracy(err_rot: Iterable[float], err_trans: Iterable[float],
                  thresholds_deg: Sequence[float] = THRESHOLDS_DEG,
                  thresholds_m: Sequence[float] = THRESHOLDS_M) -> dict[str, np.ndarray]:
    """Accuracy curves ``rot``, ``trans`` and ``both`` (paired thresholds)."""
    er = np.asarray(list(err_rot), np.float64)
    et = np.asarray(list(err_trans), np.float64)
    if er.shape != et.shape:
        raise ValueError(f"{er.size} rotation errors but {et.size} translation errors")
    if len(thresholds_deg) != len(thresholds_m):
        raise ValueError("rotation and translation thresholds must pair up (same length)")
    both = (np.zeros(len(thresholds_deg)) if er.size == 0 else
            np.array([((er < a) & (et < b)).mean() for a, b in zip(thresholds_deg, thresholds_m)]))
    return {"rot": accuracy_curve(er, thresholds_deg), "trans": accuracy_curve(et, thresholds_m),
            "both": both}


def pose_maa(err_rot: Iterable[float], err_trans: Iterable[float],
             thresholds_deg: Sequence[float] = THRESHOLDS_DEG,
             thresholds_m: Sequence[float] = THRESHOLDS_M) -> dict[str, float]:
    """``maa_rot``, ``maa_trans``, ``maa_both``: mean of the accuracy curves; plus ``n_pairs``."""
    er = list(err_rot)
    curves = pose_accuracy(er, err_trans, thresholds_deg, thresholds_m)
    return {"maa_rot": float(curves["rot"].mean()), "maa_trans": float(curves["trans"].mean()),
            "maa_both": float(curves["both"].mean()), "n_pairs": len(er)}
