"""Rematch the pairs a model says overlap, guided by the model's geometry.

A weak survey (photos in small groups, every heading, grass and trees) verifies few inliers on
pairs that see the same ground: a keypoint's nearest descriptor over the whole other photo is
often a look-alike elsewhere, and mutual NN drops it. Once a model places both photos, the
plane through its points predicts where each keypoint lands in the other photo, and matching
only inside that window (``matching.guided.guided_match``) keeps what the free matching lost.

Which pairs: both photos registered, their ground footprints (the circle the shorter image side
sees, at the camera's height above the plane) overlapping by ``MIN_OVERLAP`` or more, and fewer
than ``MAX_INLIERS`` verified inliers today; at most ``PAIRS_PER_PHOTO`` of them for each photo,
the most overlapping first, so the cost is bounded by photos, not by pairs. Each rematched pair
is verified again (pycolmap's two-view estimate, the import's options) and replaces the
database's pair only when it verifies more inliers; the caller triangulates again from them.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..features import h5io
from ..matching.guided import footprint_overlap, footprint_radius, guided_match

logger = logging.getLogger(__name__)

MIN_OVERLAP = 0.3
MAX_INLIERS = 100      # the verification's own line between a weak and a strong pair
PAIRS_PER_PHOTO = 6
RADIUS_PX = 8.0        # the window: a model a few pixels off still finds its matches
RATIO = 0.95           # inside the window look-alikes are few: a loose ratio test


@dataclass(frozen=True)
class Guide:
    """Where the run's descriptors are, and how its matcher turns them (None: not steered)."""

    feature_path: Path
    steerer: str | None = None


def guide_for(matcher_conf: Any, feature_path: str | Path) -> Guide:
    """The ``Guide`` of a run: its features file, and the steerer its matcher conf resolves to
    for those features (None for a matcher that does not steer)."""
    from ..matching import confs

    conf, matcher = confs.resolve(matcher_conf)
    conf, _ = confs.bind_features(conf, matcher, h5io.read_conf(feature_path))
    steerer = conf["model"].get("steerer")
    return Guide(Path(feature_path), str(steerer) if steerer else None)


def ground_plane(rec: pycolmap.Reconstruction) -> tuple[np.ndarray, float] | None:
    """(unit normal n, offset d) of the plane n.X = d through the model's points, the normal
    towards the cameras; None with fewer than 3 points. One pass of trimming: points further
    than 3 median deviations (trees, roofs) leave the fit."""
    xyz = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
    if len(xyz) < 3:
        return None
    keep = np.ones(len(xyz), bool)
    for _ in range(2):
        centre = np.median(xyz[keep], axis=0)
        n = np.linalg.svd(xyz[keep] - centre, full_matrices=False)[2][2]
        dist = np.abs((xyz - centre) @ n)
        keep = dist <= 3 * max(float(np.median(dist[keep])), 1e-9) * 1.4826
    cams = np.array([rec.images[i].projection_center() for i in rec.reg_image_ids()])
    if len(cams) and np.median((cams - centre) @ n) < 0:
        n = -n
    return n, float(n @ centre)


def _footprint(image: pycolmap.Image, camera: pycolmap.Camera, n: np.ndarray, d: float
               ) -> tuple[np.ndarray, float] | None:
    """Where the optical axis meets the plane, and the footprint radius; None when the camera
    is below the plane or looks away from it."""
    c = image.projection_center()
    height = float(n @ c - d)
    axis = image.viewing_direction()
    down = -float(n @ axis)
    if height <= 0 or down <= 0.2:
        return None
    hit = c + axis * (height / down)
    return hit, footprint_radius(height, camera.mean_focal_length(),
                                 min(camera.width, camera.height))


def overlapping_pairs(rec: pycolmap.Reconstruction, plane: tuple[np.ndarray, float],
                      min_overlap: float = MIN_OVERLAP) -> list[tuple[int, int, float]]:
    """(image_id1 < image_id2, overlap) for the registered photos whose footprints overlap by at
    least ``min_overlap``, most overlapping first."""
    n, d = plane
    # two axes in the plane, so the footprints are compared in plane coordinates
    e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    feet = {}
    for i in rec.reg_image_ids():
        f = _footprint(rec.images[i], rec.cameras[rec.images[i].camera_id], n, d)
        if f is not None:
            feet[i] = (np.array([f[0] @ e1, f[0] @ e2]), f[1])
    ids = sorted(feet)
    out = []
    for a, i in enumerate(ids):
        for j in ids[a + 1:]:
            (ci, ri), (cj, rj) = feet[i], feet[j]
            if np.hypot(*(ci - cj)) >= ri + rj:
                continue
            o = footprint_overlap(ci, cj, ri, rj)
            if o >= min_overlap:
                out.append((i, j, o))
    return sorted(out, key=lambda t: -t[2])


def plane_homography(rec: pycolmap.Reconstruction, i1: int, i2: int,
                     plane: tuple[np.ndarray, float]) -> np.ndarray:
    """The homography the plane induces from photo ``i1``'s pixels to ``i2``'s (COLMAP's pixel
    convention, distortion ignored: the window absorbs it)."""
    n, d = plane
    im1, im2 = rec.images[i1], rec.images[i2]
    T1, T2 = im1.cam_from_world().matrix(), im2.cam_from_world().matrix()
    R1, t1, R2, t2 = T1[:, :3], T1[:, 3], T2[:, :3], T2[:, 3]
    n1 = R1 @ n
    d1 = d + n1 @ t1  # the plane in camera 1: n1.X1 = d1
    R = R2 @ R1.T
    t = t2 - R @ t1
    K1 = rec.cameras[im1.camera_id].calibration_matrix()
    K2 = rec.cameras[im2.camera_id].calibration_matrix()
    H = K2 @ (R + np.outer(t, n1) / d1) @ np.linalg.inv(K1)
    return H / H[2, 2]


def in_plane_turn(H: np.ndarray, width: float, height: float) -> float:
    """The in-plane rotation (degrees, counter-clockwise in the image) of H at the image centre."""
    c = np.array([width / 2, height / 2, 1.0])
    w = H[2] @ c
    J = (H[:2, :2] * w - np.outer(H[:2] @ c, H[2, :2])) / (w * w)  # d(Hx)/dx at the centre
    return math.degrees(math.atan2(J[1, 0] - J[0, 1], J[0, 0] + J[1, 1]))


class _Descriptors:
    """Descriptors from the features file, read once per photo, steered on demand."""

    def __init__(self, guide: Guide):
        import torch

        self.guide, self._torch, self._cache = guide, torch, {}
        self.steerer = None
        if guide.steerer:
            from ..steerers import resolve

            self.steerer = resolve(guide.steerer)

    def get(self, name: str):
        if name not in self._cache:
            d = h5io.read_features(self.guide.feature_path, name)["descriptors"]  # (D, N)
            self._cache[name] = self._torch.from_numpy(np.ascontiguousarray(d.T, np.float32))
        return self._cache[name]

    def powers(self, turn_deg: float) -> list[int]:
        """The steer powers worth trying for a pair turned ``turn_deg``: the two nearest either
        way (the steerer's sense of rotation is its own)."""
        if self.steerer is None:
            return [0]
        step = 360.0 / self.steerer.order
        k = int(round(turn_deg / step)) % self.steerer.order
        return sorted({k, (-k) % self.steerer.order})

    def steered(self, name: str, power: int):
        d = self.get(name)
        return d if power == 0 or self.steerer is None else self.steerer.steer(d, power)


def rematch(rec: pycolmap.Reconstruction, database_path: str | Path, guide: Guide,
            min_overlap: float = MIN_OVERLAP, max_inliers: int = MAX_INLIERS,
            per_photo: int = PAIRS_PER_PHOTO, radius: float = RADIUS_PX) -> dict[str, Any]:
    """Match again, guided by ``rec``, the overlapping weak pairs (module docstring), and write
    those that verify more inliers into the database. Returns counts for report.json."""
    from .database import two_view_options

    stats = {"candidates": 0, "tried": 0, "improved": 0, "inliers_before": 0,
             "inliers_after": 0}
    plane = ground_plane(rec)
    if plane is None:
        return stats
    pairs = overlapping_pairs(rec, plane, min_overlap)
    tvg = two_view_options()
    descriptors = _Descriptors(guide)
    used = dict.fromkeys(rec.reg_image_ids(), 0)
    with pycolmap.Database.open(str(database_path)) as db:
        names = {i: rec.images[i].name for i in rec.reg_image_ids()}
        keypoints = {}
        writes = []
        for i1, i2, _ in pairs:
            before = (db.read_two_view_geometry(i1, i2).inlier_matches.shape[0]
                      if db.exists_two_view_geometry(i1, i2) else 0)
            if before >= max_inliers:
                continue
            stats["candidates"] += 1
            if used[i1] >= per_photo or used[i2] >= per_photo:
                continue
            used[i1] += 1
            used[i2] += 1
            stats["tried"] += 1
            for i in (i1, i2):
                if i not in keypoints:
                    keypoints[i] = np.asarray(db.read_keypoints(i)[:, :2], np.float64)
            H = plane_homography(rec, i1, i2, plane)
            cam1, cam2 = rec.cameras[rec.images[i1].camera_id], rec.cameras[rec.images[i2].camera_id]
            turn = in_plane_turn(H, cam1.width, cam1.height)
            best = None
            for k in descriptors.powers(turn):
                m0, _ = guided_match(keypoints[i1], descriptors.steered(names[i1], k),
                                     keypoints[i2], descriptors.get(names[i2]), H,
                                     radius=radius, ratio=RATIO)
                if best is None or (m0 >= 0).sum() > (best >= 0).sum():
                    best = m0
            idx = np.flatnonzero(best >= 0)
            if len(idx) < tvg.min_num_inliers:
                continue
            matches = np.stack([idx, best[idx]], 1).astype(np.uint32)
            geom = pycolmap.estimate_two_view_geometry(cam1, keypoints[i1], cam2, keypoints[i2],
                                                       matches, tvg)
            after = geom.inlier_matches.shape[0]
            if after > before:
                writes.append((i1, i2, matches, geom))
                stats["improved"] += 1
                stats["inliers_before"] += before
                stats["inliers_after"] += after
        with pycolmap.DatabaseTransaction(db):
            for i1, i2, matches, geom in writes:
                if db.exists_matches(i1, i2):
                    db.delete_matches(i1, i2)
                db.write_matches(i1, i2, matches)
                if db.exists_two_view_geometry(i1, i2):
                    db.delete_two_view_geometry(i1, i2)
                db.write_two_view_geometry(i1, i2, geom)
    logger.info("[map] rematch: %d overlapping weak pairs, %d matched again, %d verified more "
                "inliers (%d -> %d)", stats["candidates"], stats["tried"], stats["improved"],
                stats["inliers_before"], stats["inliers_after"])
    return stats
