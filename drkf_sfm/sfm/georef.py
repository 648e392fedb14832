"""Geo-registration of a reconstruction to EXIF GPS positions, in a local ENU frame.

Everything metric happens in one local East-North-Up frame on the WGS84 ellipsoid whose
origin is the per-component median of the images' GPS (lat, lon, alt). The same origin is
used for the pose priors written into the database, so a model mapped with priors starts out
close to this frame, but not in it: it is pulled towards the priors' own errors (on consumer
drones the EXIF altitude drifts by tens of metres over a flight, which tilts a model fitted to
it). So every model, with or without priors, goes through the robust Sim3 fit here, and for
nadir surveys through the levelling step (``vertical="auto"``) that takes "down" from the
cameras' viewing directions instead of from GPS altitude.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import pycolmap

logger = logging.getLogger(__name__)

LLA = tuple[float, float, float]

# A camera this far from its GPS after registration (and 10x the median residual) is flagged.
SUSPECT_MIN_M = 100.0
SUSPECT_FACTOR = 10.0
CRS_DESCRIPTION = "local ENU (x east, y north, z up; metres), WGS84 ellipsoid"

# A track whose second singular value is below this fraction of the first is treated as a
# straight line: the roll about that line is then not fixed by the GPS positions (observed on
# caliterra's first strip, singular values 89 / 2.1 / 0.9 m).
MIN_SPREAD_RATIO = 0.1
# ...and below this spread in metres the second direction is GPS noise, whatever the ratio.
MIN_SPREAD_M = 5.0


def fill_altitudes(gps: Mapping[str, tuple[float, float, float | None] | None]
                   ) -> dict[str, LLA | None]:
    """The one rule for a fix without altitude: the median altitude of the fixes that have one
    (0 when none has); the vertical prior is weak, and a photo far below its neighbours is not."""
    known = [p[2] for p in gps.values() if p is not None and p[2] is not None]
    fill = float(np.median(known)) if known else 0.0
    return {n: None if p is None else (p[0], p[1], fill if p[2] is None else p[2]) for n, p in gps.items()}


def enu_origin(gps: Mapping[str, LLA | None]) -> LLA | None:
    """Per-component median of the GPS positions (robust to a few wild fixes); None if no GPS."""
    lla = np.array([p for p in fill_altitudes(gps).values() if p is not None], dtype=np.float64)
    if len(lla) == 0:
        return None
    lat, lon, alt = np.median(lla, axis=0)
    return (float(lat), float(lon), float(alt))


def _transform() -> pycolmap.GPSTransform:
    # pycolmap's default ellipsoid is GRS80; EXIF GPS is WGS84.
    return pycolmap.GPSTransform(pycolmap.GPSTransformEllipsoid.WGS84)


def to_enu(gps: Mapping[str, LLA | None], origin: LLA) -> dict[str, np.ndarray]:
    """ENU position (3,) in metres of every image that has GPS."""
    gps = fill_altitudes(gps)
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
    # One glitched fix kilometres away would make any survey look like a line; the robust
    # Sim3 ignores it, so the shape test does too (same rule as ``GeoResult.suspects``).
    p = np.asarray(positions, dtype=np.float64)
    d = np.linalg.norm(p[:, :2] - np.median(p[:, :2], axis=0), axis=1)
    s = spread(p[d <= max(SUSPECT_MIN_M, SUSPECT_FACTOR * float(np.median(d)))])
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
    vertical: str = ""
    nadir_tilt_deg: float | None = None   # mean viewing direction vs straight down
    shared_view: bool = False              # nearly all cameras look the same way (a block)

    def stats(self) -> dict[str, Any]:
        if not self.residuals:
            return {}
        r = np.array(list(self.residuals.values()))
        out: dict[str, Any] = {}
        for k, name in enumerate(("horizontal_m", "vertical_m")):
            out[name] = {"median": float(np.median(r[:, k])), "mean": float(np.mean(r[:, k])),
                         "max": float(np.max(r[:, k]))}
        return out

    def suspects(self, min_m: float = SUSPECT_MIN_M, factor: float = SUSPECT_FACTOR) -> list[str]:
        """Images whose camera sits implausibly far from its GPS after registration (horizontal
        residual above both ``min_m`` and ``factor`` x the median): a wrong registration (e.g.
        repetitive texture) or a GPS glitch, worth a look either way. Worst first."""
        if not self.residuals:
            return []
        limit = max(min_m, factor * float(np.median([h for h, _ in self.residuals.values()])))
        bad = [n for n, (h, _) in self.residuals.items() if h > limit]
        return sorted(bad, key=lambda n: -self.residuals[n][0])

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
            d["vertical"] = self.vertical
            d["mean_view_tilt_from_nadir_deg"] = self.nadir_tilt_deg
            d["cameras_share_view_direction"] = self.shared_view
        if self.residuals:
            d["residuals"] = self.stats()
            d["per_image"] = {n: {"horizontal_m": h, "vertical_m": v}
                              for n, (h, v) in sorted(self.residuals.items())}
        return d


def drop_suspects(rec: pycolmap.Reconstruction, geo: GeoResult) -> dict[str, float]:
    """De-register ``geo.suspects()`` from ``rec`` (their observations go with them) and forget
    their residuals; returns {name: horizontal distance to its GPS (m)}.

    A camera hundreds of metres and ten medians away from its GPS is almost always placed on
    the wrong copy of a repetitive scene; a photo left out is a smaller harm to a survey than
    one drawn in the wrong place, and the report says which was dropped and why.
    """
    dropped = {}
    for name in geo.suspects():
        image = rec.find_image_with_name(name)
        if image is not None and image.has_pose:
            rec.deregister_frame(image.frame_id)
            dropped[name] = round(float(geo.residuals.pop(name)[0]), 1)
    return dropped


def residuals(rec: pycolmap.Reconstruction, gps_enu: Mapping[str, np.ndarray]
              ) -> dict[str, tuple[float, float]]:
    """Horizontal and vertical distance (m) of each registered camera centre to its GPS."""
    out = {}
    for image in rec.images.values():
        if image.has_pose and image.name in gps_enu:
            d = image.projection_center() - gps_enu[image.name]
            out[image.name] = (float(np.hypot(d[0], d[1])), float(abs(d[2])))
    return out


# A survey counts as nadir (camera "down" = gravity) when at least NADIR_MIN_FRACTION of the
# cameras look within this angle of their mean viewing direction. Not "every camera": on
# seneca one misregistered camera, 77 degrees off, was enough to disable levelling.
MAX_NADIR_SPREAD_DEG = 35.0
NADIR_MIN_FRACTION = 0.9
VERTICAL_MODES = ("auto", "level", "gps")
# ``auto`` keeps the plain 3D fit of a nadir survey when the GPS altitude agrees with the model
# (median |height residual| of the inliers at most GPS_ALTITUDE_CONSISTENT_M) and the fit tilts
# the mean view at most MAX_FIT_TILT_DEG from straight down: such an altitude sets the tilt
# better than "the mean view points straight down" (fixed wings fly nose-up, gimbals sit a
# degree or two off nadir). On seneca (fixed wing) the 3D fit left 0.7 m at a 2.2 degree tilt.
# A drifting altitude either leaves large residuals or, when a tilt absorbs it (two strips at
# different GPS heights), tilts the model far more than that (caliterra's strips: ~30 degrees).
GPS_ALTITUDE_CONSISTENT_M = 2.0
MAX_FIT_TILT_DEG = 5.0


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation matrix taking unit vector ``a`` to unit vector ``b``."""
    axis = np.cross(a, b)
    sin, cos = np.linalg.norm(axis), float(np.dot(a, b))
    if sin < 1e-12:
        return np.eye(3) if cos > 0 else np.diag([1.0, -1.0, -1.0])
    return pycolmap.Rotation3d(axis / sin * np.arctan2(sin, cos)).matrix()


def nadir_down(rec: pycolmap.Reconstruction, names: Sequence[str]) -> np.ndarray | None:
    """Mean viewing direction of the cameras if nearly all of them look roughly the same way
    (``NADIR_MIN_FRACTION`` within ``MAX_NADIR_SPREAD_DEG``; the mean is then taken over those),
    else None."""
    views = np.array([rec.find_image_with_name(n).viewing_direction() for n in names])
    down = views.mean(axis=0)
    for _ in range(3):  # re-centre on the cameras that agree, so an outlier does not tilt it
        down /= np.linalg.norm(down)
        close = np.degrees(np.arccos(np.clip(views @ down, -1.0, 1.0))) <= MAX_NADIR_SPREAD_DEG
        if close.mean() < NADIR_MIN_FRACTION:
            return None
        down = views[close].mean(axis=0)
    return down / np.linalg.norm(down)


def _ransac(max_error: float) -> pycolmap.RANSACOptions:
    ransac = pycolmap.RANSACOptions(max_error=max_error)
    ransac.random_seed = 0
    return ransac


def _similarity_2d(src: np.ndarray, tgt: np.ndarray) -> tuple[complex, complex]:
    """Least-squares 2D similarity tgt = a * src + b on points as complex numbers (closed form)."""
    zs, zt = src[:, 0] + 1j * src[:, 1], tgt[:, 0] + 1j * tgt[:, 1]
    ms, mt = zs.mean(), zt.mean()
    a = np.vdot(zs - ms, zt - mt) / np.vdot(zs - ms, zs - ms)
    return complex(a), complex(mt - a * ms)


def _level_sim3(sim: pycolmap.Sim3d, centres: np.ndarray, down_model: np.ndarray,
                target: np.ndarray, inliers: np.ndarray) -> pycolmap.Sim3d | None:
    """Refine a 3D GPS fit ``sim`` so that ``down_model`` (the cameras' mean viewing direction
    in the model frame, from ``nadir_down``) points down.

    Rotates the model about the inliers' centroid until the mean viewing direction is -z, then
    refits the horizontal part (closed-form 2D similarity on the RANSAC inliers) and takes the
    height offset as the median: the GPS altitude no longer sets the tilt, so a drifting
    altitude cannot roll the model about the flight line.
    """
    moved = np.array([sim * c for c in centres])
    down = sim.rotation.matrix() @ down_model
    down /= np.linalg.norm(down)
    R = _rotation_between(-down, np.array([0.0, 0.0, 1.0]))
    c0 = moved[inliers].mean(axis=0)
    level = pycolmap.Sim3d(1.0, pycolmap.Rotation3d(R), c0 - R @ c0)
    lev = np.array([level * c for c in moved])
    a, b = _similarity_2d(lev[inliers], target[inliers])
    if abs(a) < 1e-9:
        return None
    yaw = pycolmap.Sim3d(abs(a), pycolmap.Rotation3d(np.array([0.0, 0.0, np.angle(a)])),
                         np.array([b.real, b.imag, 0.0]))
    out = np.array([yaw * c for c in lev])
    dz = float(np.median(target[inliers, 2] - out[inliers, 2]))
    return pycolmap.Sim3d(1.0, pycolmap.Rotation3d(), np.array([0.0, 0.0, dz])) * yaw * level * sim


def georegister(rec: pycolmap.Reconstruction, gps: Mapping[str, LLA | None],
                origin: LLA | None = None, max_error: float = 15.0,
                min_common_images: int = 3, vertical: str = "auto") -> GeoResult:
    """Align ``rec`` in place to the GPS positions with a robust Sim3 (pycolmap LO-RANSAC on the
    camera centres).

    ``max_error`` is the RANSAC inlier threshold in metres (2-3x the GPS error).
    ``vertical``: ``gps`` fits all three GPS axes; ``level`` takes the cameras' mean viewing
    direction as down and uses the GPS altitude only for the height offset (consumer GPS/baro
    altitude drifts by tens of metres and would otherwise roll the model about the flight
    line); ``auto`` levels nadir surveys (90 % of the cameras within 35 deg of one direction)
    unless the 3D fit shows a consistent GPS altitude (``GPS_ALTITUDE_CONSISTENT_M``).
    Refuses, with a warning and ``registered=False``, when the registered cameras' GPS
    positions are too few or collinear.
    """
    if vertical not in VERTICAL_MODES:
        raise ValueError(f"vertical must be one of {VERTICAL_MODES}, not {vertical!r}")
    origin = origin or enu_origin(gps)
    if origin is None:
        return GeoResult(None, False, "no image has GPS")
    gps_enu = to_enu(gps, origin)
    names = sorted(n for n in gps_enu
                   if (im := rec.find_image_with_name(n)) is not None and im.has_pose)
    result = GeoResult(origin, False, num_gps=len(gps_enu), gps_enu=gps_enu)
    target = np.array([gps_enu[n] for n in names]).reshape(-1, 3)
    reason = degenerate_reason(target)
    if reason:
        result.reason = reason
        logger.warning("Not geo-registering: %s.", reason)
        return result
    sim = pycolmap.align_reconstruction_to_locations(
        rec, names, target, min_common_images=min_common_images,
        ransac_options=_ransac(max_error))
    if sim is None:
        result.reason = "robust Sim3 found no consensus between model and GPS"
        logger.warning("Not geo-registering: %s (threshold %.1f m).", result.reason, max_error)
        return result
    result.vertical = "GPS altitude fitted (3D similarity)"
    if vertical != "gps":
        down = nadir_down(rec, names)
        if down is None and vertical == "level":
            logger.warning("Cameras do not share one viewing direction: fitting the GPS "
                           "altitude instead of levelling.")
        if down is not None:
            centres = np.array([rec.find_image_with_name(n).projection_center() for n in names])
            fitted = np.array([sim * c for c in centres]) - target
            inliers = np.linalg.norm(fitted, axis=1) <= max_error
            if inliers.sum() < 3:
                inliers[:] = True
            dz = float(np.median(np.abs(fitted[inliers, 2])))
            view = sim.rotation.matrix() @ down
            tilt = float(np.degrees(np.arccos(np.clip(-view[2] / np.linalg.norm(view), -1, 1))))
            if (vertical == "auto" and dz <= GPS_ALTITUDE_CONSISTENT_M
                    and tilt <= MAX_FIT_TILT_DEG):
                result.vertical = (f"GPS altitude fitted (3D similarity): it agrees with the "
                                   f"model within {dz:.1f} m (median) at a {tilt:.1f} degree "
                                   f"tilt from nadir, so it sets the tilt")
            else:
                levelled = _level_sim3(sim, centres, down, target, inliers)
                if levelled is not None:
                    sim = levelled
                    result.vertical = ("levelled: mean viewing direction = down, "
                                       "GPS altitude sets the height offset only")
    rec.transform(sim)
    result.sim, result.registered = sim, True
    result.residuals = residuals(rec, gps_enu)
    result.num_inliers = int(sum(result.residuals[n][0] <= max_error for n in names))
    views = np.array([rec.find_image_with_name(n).viewing_direction() for n in names])
    result.nadir_tilt_deg = float(np.degrees(np.arccos(np.clip(
        -views.mean(axis=0)[2] / np.linalg.norm(views.mean(axis=0)), -1, 1))))
    result.shared_view = nadir_down(rec, names) is not None
    return result


def centre_agreement(a: pycolmap.Reconstruction, b: pycolmap.Reconstruction
                     ) -> dict[str, Any] | None:
    """Camera-centre distance (m, in a's frame) after a least-squares Sim3 b -> a.

    Both models are metric ENU after geo-registration, but the GPS fit of each is noisy; the
    best Sim3 between the two shows how much the shapes themselves differ (e.g. whether
    the GPS priors bend the model).
    """
    ca = {im.name: im.projection_center() for im in a.images.values() if im.has_pose}
    cb = {im.name: im.projection_center() for im in b.images.values() if im.has_pose}
    common = sorted(set(ca) & set(cb))
    if len(common) < 3:
        return None
    src = np.array([cb[n] for n in common])
    tgt = np.array([ca[n] for n in common])
    sim = pycolmap.estimate_sim3d(src, tgt)
    if sim is None:
        return None
    d = np.linalg.norm(np.array([sim * p for p in src]) - tgt, axis=1)
    return {"common_images": len(common), "scale": float(sim.scale),
            "median_m": float(np.median(d)), "max_m": float(np.max(d)),
            "rms_m": float(np.sqrt(np.mean(d ** 2)))}
