"""GPS residuals of a geo-registered model: camera centre minus EXIF GPS, by strip direction.

A GPS time lag (or a lever arm) shifts the camera centres along the track, so the along-axis
residual flips sign between strips flown in opposite directions, while a bent model shows up
as a trend with position. ``residual_pattern`` splits the residuals along / across the main
flight axis (``flight_axis``) by the direction each strip was flown (``strip_directions``).
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import pycolmap

# An image whose track runs more than this off the main flight axis is at a turn.
STRIP_TURN_DEG = 60.0


def residual_vectors(rec: pycolmap.Reconstruction, gps_enu: Mapping[str, np.ndarray]
                     ) -> dict[str, np.ndarray]:
    """Camera centre minus GPS (ENU metres) of every registered image with GPS."""
    out = {}
    for im in rec.images.values():
        if im.has_pose and im.name in gps_enu:
            out[im.name] = np.asarray(im.projection_center()) - gps_enu[im.name]
    return out


def flight_axis(gps_enu: Mapping[str, np.ndarray]) -> np.ndarray:
    """Unit (east, north) direction of the flight lines: the length-weighted mean heading of
    the GPS steps in capture order, modulo 180 degrees (doubled angles), so that strips
    flown both ways agree and a subset of short strips is not taken across them."""
    xy = np.array([gps_enu[n][:2] for n in sorted(gps_enu)])
    z = np.diff(xy, axis=0) @ np.array([1.0, 1j])
    a = 0.5 * np.angle(np.sum(np.abs(z) * np.exp(2j * np.angle(z))))
    return np.array([np.cos(a), np.sin(a)])


def strip_directions(gps_enu: Mapping[str, np.ndarray], axis: np.ndarray
                     ) -> dict[str, tuple[int, int]]:
    """Image name -> (strip index, direction) along ``axis``, from the GPS track in name order.

    Direction is +1/-1 for an image flown forward/backward along the main axis (central
    difference of its neighbours' positions), 0 where the track runs more than
    ``STRIP_TURN_DEG`` off the axis (a turn, or a line flown across the others); a strip is
    a run of images with one direction.
    """
    names = sorted(gps_enu)
    xy = np.array([gps_enu[n][:2] for n in names])
    out: dict[str, tuple[int, int]] = {}
    strip, last = -1, 0
    for k, n in enumerate(names):
        d = xy[min(k + 1, len(xy) - 1)] - xy[max(k - 1, 0)]
        norm = float(np.linalg.norm(d))
        along = float(d @ axis) / norm if norm > 0 else 0.0
        direction = 0 if abs(along) < np.cos(np.radians(STRIP_TURN_DEG)) else int(np.sign(along))
        if direction and direction != last:
            strip += 1
        if direction:
            last = direction
        out[n] = (strip, direction)
    return out


def residual_pattern(res: Mapping[str, np.ndarray], gps_enu: Mapping[str, np.ndarray]
                     ) -> dict[str, Any]:
    """Signed residuals along / across the main flight axis, split by strip direction.

    A GPS time lag (or a lever arm) shifts the camera centres along the track, so the
    along-axis residual flips sign between strips flown in opposite directions, while a
    bent model shows up as a trend with position. Vertical: the slope against capture order
    (EXIF altitude can drift over a flight).
    """
    names = sorted(n for n in res if n in gps_enu)
    if len(names) < 3:
        return {}
    axis = flight_axis(gps_enu)
    # strips come from the whole GPS track, so unregistered images do not merge strips
    strips = strip_directions(gps_enu, axis)
    r = np.array([res[n] for n in names])
    along, across = r[:, :2] @ axis, r[:, :2] @ np.array([-axis[1], axis[0]])
    direction = np.array([strips[n][1] for n in names])
    out: dict[str, Any] = {
        "num_strips": len({strips[n][0] for n in names if strips[n][1]}),
        "off_axis_images": int((direction == 0).sum()),
        "main_axis_enu": [float(axis[0]), float(axis[1])]}
    for key, mask in (("forward", direction > 0), ("backward", direction < 0)):
        if mask.any():
            out[key] = {"images": int(mask.sum()),
                        "along_median_m": float(np.median(along[mask])),
                        "across_median_m": float(np.median(across[mask]))}
    order = np.arange(len(names), dtype=np.float64)
    out["vertical_slope_m_per_image"] = float(np.polyfit(order, r[:, 2], 1)[0])
    out["per_image"] = {n: {"strip": strips[n][0], "direction": strips[n][1],
                            "along_m": float(a), "across_m": float(c), "up_m": float(u)}
                        for n, a, c, u in zip(names, along, across, r[:, 2])}
    return out
