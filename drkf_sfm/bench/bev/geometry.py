"""BEV geometry: in-plane rotation, pinhole projection, the rolled camera and sparse depth.

- **Cameras.** ``R``, ``t`` are COLMAP's ``cam_from_world`` (``x_cam = R X + t``); ``K`` is a
  PINHOLE matrix in the extractors' pixel convention (top-left pixel centre at (0, 0)), i.e.
  COLMAP's cx, cy minus 0.5.
- **Rotation angle.** The in-plane angle of ``R_rel = R1 R0^T`` (cam1_from_cam0): with ``M`` its
  upper-left 2x2 block, ``atan2(M10 - M01, M00 + M11)`` in [0, 360). It is the angle of the
  rotation about the optical axis that best fits ``M`` (the conformal part of M). For
  ``R1 = Rz(a) R0`` it is exactly ``a``; swapping the images gives ``360 - a``; for any R_rel,
  ``Rz(phi) R_rel`` has angle ``+ phi`` exactly (so a synthetic roll moves a pair to a chosen
  bin), and it does not depend on the world frame. It is well defined while the optical axes
  are not far apart (nadir and near-nadir views); image content of camera 0 appears rotated by
  +angle (x towards y, i.e. clockwise on screen) in camera 1.
- **Depth.** A float32 (H, W) map in metres (z in the camera frame, 0 = unknown), saved with
  ``numpy.savez_compressed`` under the key ``depth``: a z-buffer of the 3D points the image
  itself observes in the sparse model, projected with K, R, t into the pixel that contains
  them; sparse, but exact (no dense MVS on CPU).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np
import pycolmap

from ...atomic import atomic_path
from ...errors import UserError

# A match is "correct" in the pictures when its depth-based reprojection is this close (px).
CORRECT_PX = 1.5
# Sparse depth: a keypoint takes the depth of the nearest depth sample within this radius (px).
DEPTH_RADIUS_PX = 10.0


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


def points_of(rec: pycolmap.Reconstruction, view: View) -> np.ndarray:
    """World coordinates (N, 3) of the 3D points ``view`` observes, in point-id order."""
    ids = sorted(view.point_ids)
    return np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
