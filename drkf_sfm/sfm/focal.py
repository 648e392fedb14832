"""The focal-length prior of a photo, in pixels of the file, with how far to trust it.

COLMAP's own rule (35-mm equivalent over the image's long side, else its sensor database,
else 1.2 x the long side) goes wrong on the photos drones write most: a 16:9 frame cut from a
4:3 sensor, whose 35-mm equivalent describes the whole sensor, and resized files whose
focal-plane tags still describe the original. In order of trust:

1. focal length (mm) and the sensor width of the camera (``SENSOR_WIDTH_MM``, by EXIF model);
2. focal length (mm) and the focal-plane resolution tags, rescaled to the file's size
   (``exif.rescale_focal``); where a sensor width is known too and the two disagree by more
   than ``AGREE``, the tags are stale and the sensor width wins;
3. the 35-mm equivalent over the diagonal of the *sensor's* frame (a 16:9 frame is taken as a
   full-width crop of a 4:3 sensor, the format of nearly every drone camera; 3:2 and 4:3 frames
   as the sensor's own);
4. none: 1.2 x the long side, COLMAP's fallback.

The long side of the photo is taken to span the sensor's long side (true of full-frame photos
and of the full-width 16:9 crops drones write).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

# Sensor widths (mm, long side) of common survey cameras, by their EXIF Model tag.
_INCH_1_2_3, _INCH_1, _INCH_4_3, _INCH_1_2 = 6.17, 13.2, 17.3, 6.4
SENSOR_WIDTH_MM = {
    # DJI (EXIF Model is the camera's code)
    "FC300S": _INCH_1_2_3, "FC300X": _INCH_1_2_3, "FC300C": _INCH_1_2_3,  # Phantom 3
    "FC330": _INCH_1_2_3,  # Phantom 4
    "FC6310": _INCH_1, "FC6310S": _INCH_1, "FC6310R": _INCH_1,  # Phantom 4 Pro / RTK
    "FC220": _INCH_1_2_3,  # Mavic Pro
    "FC2103": _INCH_1_2_3,  # Mavic Air
    "FC2220": _INCH_1_2_3,  # Mavic 2 Zoom
    "L1D-20c": _INCH_1,  # Mavic 2 Pro
    "FC7203": _INCH_1_2_3, "FC7303": _INCH_1_2_3,  # Mavic Mini, Mini 2
    "FC3170": _INCH_1_2,  # Air 2
    "FC3411": _INCH_1,  # Air 2S
    "L2D-20c": _INCH_4_3,  # Mavic 3
    "M3E": _INCH_4_3,  # Mavic 3 Enterprise
    "FC6510": _INCH_1, "FC6520": _INCH_4_3,  # Zenmuse X4S, X5S
    # compact cameras flown on survey drones (the shared surveys among them)
    "Canon PowerShot SX260 HS": _INCH_1_2_3,
    "Canon PowerShot ELPH 300 HS": _INCH_1_2_3,
    "Canon PowerShot S100": 7.44,  # 1/1.7"
}
WIDE_CROP = 1.7  # frames this wide (16:9) are crops; 3:2 and 4:3 are sensors' own formats
AGREE = 0.10  # focal-plane tags within 10 % of the sensor-width focal are taken as current
FALLBACK_FACTOR = 1.2  # COLMAP's: 1.2 x the long side when EXIF has nothing
DIAGONAL_35MM = math.hypot(36.0, 24.0)

# Relative standard deviation of each source (how far bundle adjustment may move it).
STD = {"sensor": 0.02, "focal_plane": 0.03, "35mm": 0.06, "fallback": 0.3}


@dataclass(frozen=True)
class FocalPrior:
    focal: float  # pixels of the file
    source: str  # sensor | focal_plane | 35mm | fallback
    rel_std: float

    @property
    def known(self) -> bool:
        return self.source != "fallback"


def _number(tags: dict[str, Any], key: str) -> float | None:
    v = tags.get(key)
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) and v > 0 else None


def focal_prior(tags: dict[str, Any], width: int, height: int, focal_plane_px: float | None = None
                ) -> FocalPrior:
    """The focal prior of a ``width`` x ``height`` file from its EXIF ``tags``.

    ``focal_plane_px``: the focal from the focal-plane tags, already rescaled to the file
    (``exif``'s job, which knows the tags' original pixel size).
    """
    long_side = max(width, height)
    f_mm = _number(tags, "FocalLength")
    sensor = SENSOR_WIDTH_MM.get(str(tags.get("Model", "")).strip())
    from_sensor = f_mm / sensor * long_side if (f_mm and sensor) else None
    if focal_plane_px and (from_sensor is None or abs(focal_plane_px / from_sensor - 1) <= AGREE):
        return FocalPrior(focal_plane_px, "focal_plane", STD["focal_plane"])
    if from_sensor:
        return FocalPrior(from_sensor, "sensor", STD["sensor"])
    f35 = _number(tags, "FocalLengthIn35mmFilm")
    if f35:
        short = min(width, height)
        if long_side / short > WIDE_CROP:  # a 16:9 full-width crop of a 4:3 sensor
            short = long_side * 3 / 4
        return FocalPrior(f35 / DIAGONAL_35MM * math.hypot(long_side, short), "35mm", STD["35mm"])
    return FocalPrior(FALLBACK_FACTOR * long_side, "fallback", STD["fallback"])
