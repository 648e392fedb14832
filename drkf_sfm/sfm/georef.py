"""Geo-registration of a reconstruction to EXIF GPS positions, in a local ENU frame.

Everything metric happens in one local East-North-Up frame on the WGS84 ellipsoid whose
origin is the per-component median of the images' GPS (lat, lon, alt). The same origin is
used for the pose priors written into the database, so a model mapped with priors already
sits in this frame; the robust Sim3 here then only refines it (and does the whole job for a
model mapped without priors).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import pycolmap

logger = logging.getLogger(__name__)

LLA = tuple[float, float, float]

CRS_DESCRIPTION = "local ENU (x east, y north, z up; metres), WGS84 ellipsoid"

# A track whose second singular value is below this fraction of the first is treated as a
# straight line: the roll about that line is then not fixed by the GPS positions (observed on
# caliterra's first strip, singular values 89 / 2.1 / 0.9 m).
MIN_SPREAD_RATIO = 0.1
# ...and below this spread in metres the second direction is GPS noise, whatever the ratio.
MIN_SPREAD_M = 5.0


def enu_origin(gps: Mapping[str, LLA | None]) -> LLA | None:
    """Per-component median of the GPS positions (robust to a few wild fixes); None if no GPS."""
    lla = np.array([p for p in gps.values() if p is not None], dtype=np.float64)
    if len(lla) == 0:
        return None
    lat, lon, alt = np.median(lla, axis=0)
    return (float(lat), float(lon), float(alt))


def _transform() -> pycolmap.GPSTransform:
    # pycolmap's default ellipsoid is GRS80; EXIF GPS is WGS84.
    return pycolmap.GPSTransform(pycolmap.GPSTransformEllipsoid.WGS84)


def to_enu(gps: Mapping[str, LLA | None], origin: LLA) -> dict[str, np.ndarray]:
    """ENU position (3,) in metres of every image that has GPS."""
    names = [n for n, p in gps.items() if p is not None]
    if not names:
        return {}
    lla = np.array([gps[n] for n in names], dtype=np.float64)
    enu = _transform().ellipsoid_to_enu(lla, *origin)
    return {n: np.asarray(e, dtype=np.float64) for n, e in zip(names, enu)}


def enu_to_lla(enu: np.ndarray, origin: LLA) -> np.ndarray:
    """(N, 3) ENU metres -> (N, 3) lat, lon, alt."""
    return np.asarray(_transform().enu_to_ellipsoid(np.atleast_2d(enu), *origin))


def spread(positions: np.ndarray) -> np.ndarray:
    """Singular values (metres) of the centred positions (N, 3), largest first."""
    p = np.asarray(positions, dtype=np.float64)
    if len(p) < 2:
        return np.zeros(3)
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    return np.pad(s, (0, 3 - len(s)))


def degenerate_reason(positions: np.ndarray) -> str | None:
    """Why these positions cannot fix a similarity transform, or None if they can."""
    if len(positions) < 3:
        return f"only {len(positions)} images with GPS (need at least 3)"
    s = spread(positions)
    if s[1] < max(MIN_SPREAD_RATIO * s[0], MIN_SPREAD_M):
        return (f"GPS positions are nearly collinear (spread {s[0]:.1f} / {s[1]:.1f} / "
                f"{s[2]:.1f} m): the roll about the flight line is undetermined")
    return None


@dataclass
class GeoResult:
    """Outcome of geo-registration; ``to_dict`` is what goes into the report."""

    origin: LLA | None
    registered: bool
    reason: str = ""
    sim: pycolmap.Sim3d | None = None
    num_gps: int = 0
    num_inliers: int = 0
    residuals: dict[str, tuple[float, float]] = field(default_factory=dict)  # name -> (h, v)
    gps_enu: dict[str, np.ndarray] = field(default_factory=dict)

    def stats(self) -> dict[str, Any]:
        if not self.residuals:
            return {}
        r = np.array(list(self.residuals.values()))
        out: dict[str, Any] = {}
        for k, name in enumerate(("horizontal_m", "vertical_m")):
            out[name] = {"median": float(np.median(r[:, k])), "mean": float(np.mean(r[:, k])),
                         "max": float(np.max(r[:, k]))}
        return out

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"registered": self.registered, "reason": self.reason,
                             "num_images_with_gps": self.num_gps}
        if self.origin is not None:
            d["crs"] = CRS_DESCRIPTION
            d["origin"] = {"lat": self.origin[0], "lon": self.origin[1], "alt": self.origin[2]}
        if self.sim is not None:
            d["sim3"] = {"scale": float(self.sim.scale),
                         "rotation_xyzw": [float(v) for v in self.sim.rotation.quat],
                         "translation": [float(v) for v in self.sim.translation]}
            d["num_inliers"] = self.num_inliers
        if self.residuals:
            d["residuals"] = self.stats()
            d["per_image"] = {n: {"horizontal_m": h, "vertical_m": v}
                              for n, (h, v) in sorted(self.residuals.items())}
        return d


def residuals(rec: pycolmap.Reconstruction, gps_enu: Mapping[str, np.ndarray]
              ) -> dict[str, tuple[float, float]]:
    """Horizontal and vertical distance (m) of each registered camera centre to its GPS."""
    out = {}
    for image in rec.images.values():
        if image.has_pose and image.name in gps_enu:
            d = image.projection_center() - gps_enu[image.name]
            out[image.name] = (float(np.hypot(d[0], d[1])), float(abs(d[2])))
    return out


def georegister(rec: pycolmap.Reconstruction, gps: Mapping[str, LLA | None],
                origin: LLA | None = None, max_error: float = 15.0,
                min_common_images: int = 3) -> GeoResult:
    """Align ``rec`` in place to the GPS positions with a robust Sim3 (LO-RANSAC in pycolmap).

    ``max_error`` is the RANSAC inlier threshold in metres (2-3x the GPS error). Refuses, with
    a warning and ``registered=False``, when the registered cameras' GPS positions are too few
    or collinear. Residuals are reported either way when the model is already in ENU.
    """
    origin = origin or enu_origin(gps)
    if origin is None:
        return GeoResult(None, False, "no image has GPS")
    gps_enu = to_enu(gps, origin)
    names = sorted(n for n in gps_enu
                   if (im := rec.find_image_with_name(n)) is not None and im.has_pose)
    result = GeoResult(origin, False, num_gps=len(gps_enu), gps_enu=gps_enu)
    reason = degenerate_reason(np.array([gps_enu[n] for n in names]).reshape(-1, 3))
    if reason:
        result.reason = reason
        logger.warning("Not geo-registering: %s.", reason)
        return result
    ransac = pycolmap.RANSACOptions(max_error=max_error)
    ransac.random_seed = 0
    sim = pycolmap.align_reconstruction_to_locations(
        rec, names, np.array([gps_enu[n] for n in names]),
        min_common_images=min_common_images, ransac_options=ransac)
    if sim is None:
        result.reason = "robust Sim3 found no consensus between model and GPS"
        logger.warning("Not geo-registering: %s (threshold %.1f m).", result.reason, max_error)
        return result
    rec.transform(sim)
    result.sim, result.registered = sim, True
    result.residuals = residuals(rec, gps_enu)
    result.num_inliers = int(sum(np.linalg.norm(
        rec.find_image_with_name(n).projection_center() - gps_enu[n]) <= max_error for n in names))
    return result
