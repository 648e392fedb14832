"""Camera priors from EXIF: focal length (rescaled for resized photos) and GPS.

pycolmap reads the focal prior itself (``infer_camera_from_image``), but it trusts the
FocalPlane resolution tags, which go stale when a photo is downscaled without rewriting
them (the prior then comes out several times too large). We compare the pixel size the
EXIF claims with the file's own size and rescale. Raw tags come from a small standard-library
JPEG/TIFF reader so that Pillow need not be a dependency.
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pycolmap

logger = logging.getLogger(__name__)

# COLMAP's own fallback when nothing in EXIF gives a focal length.
DEFAULT_FOCAL_FACTOR = 1.2

# TIFF tag ids we read (IFD0 / Exif sub-IFD / GPS sub-IFD).
_TAGS = {
    0x010F: "Make", 0x0110: "Model", 0x0112: "Orientation",
    0x0100: "ImageWidth", 0x0101: "ImageLength",
    0x8769: "ExifIFD", 0x8825: "GPSIFD",
    0x920A: "FocalLength", 0xA405: "FocalLengthIn35mmFilm",
    0xA20E: "FocalPlaneXResolution", 0xA20F: "FocalPlaneYResolution",
    0xA210: "FocalPlaneResolutionUnit",
    0xA002: "PixelXDimension", 0xA003: "PixelYDimension",
    0x0132: "DateTime", 0x9003: "DateTimeOriginal", 0x9291: "SubSecTimeOriginal",
}
_GPS_TAGS = {
    0x0001: "GPSLatitudeRef", 0x0002: "GPSLatitude", 0x0003: "GPSLongitudeRef",
    0x0004: "GPSLongitude", 0x0005: "GPSAltitudeRef", 0x0006: "GPSAltitude",
}
# TIFF type -> (struct code, size in bytes)
_TYPES = {1: ("B", 1), 2: ("s", 1), 3: ("H", 2), 4: ("I", 4), 5: ("II", 8), 6: ("b", 1),
          7: ("B", 1), 8: ("h", 2), 9: ("i", 4), 10: ("ii", 8), 11: ("f", 4), 12: ("d", 8)}


def _read_ifd(tiff: bytes, offset: int, endian: str, names: dict[int, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if offset + 2 > len(tiff):
        return out
    (count,) = struct.unpack_from(endian + "H", tiff, offset)
    for k in range(count):
        entry = offset + 2 + 12 * k
        if entry + 12 > len(tiff):
            break
        tag, typ, n = struct.unpack_from(endian + "HHI", tiff, entry)
        if tag not in names or typ not in _TYPES:
            continue
        code, size = _TYPES[typ]
        total = size * n
        pos = entry + 8 if total <= 4 else struct.unpack_from(endian + "I", tiff, entry + 8)[0]
        if pos + total > len(tiff):
            continue
        if typ == 2:
            value: Any = tiff[pos:pos + n].split(b"\0", 1)[0].decode("latin-1").strip()
        elif typ in (5, 10):
            raw = struct.unpack_from(endian + code[0] * (2 * n), tiff, pos)
            value = [a / b if b else float("nan") for a, b in zip(raw[::2], raw[1::2])]
        else:
            value = list(struct.unpack_from(endian + code * n, tiff, pos))
        if isinstance(value, list) and len(value) == 1:
            value = value[0]
        out[names[tag]] = value
    return out


def _parse_tiff(tiff: bytes) -> dict[str, Any]:
    endian = {b"II": "<", b"MM": ">"}.get(tiff[:2])
    if endian is None:
        return {}
    (ifd0,) = struct.unpack_from(endian + "I", tiff, 4)
    tags = _read_ifd(tiff, ifd0, endian, _TAGS)
    for key, names in (("ExifIFD", _TAGS), ("GPSIFD", _GPS_TAGS)):
        if isinstance(tags.get(key), int):
            tags.update(_read_ifd(tiff, tags.pop(key), endian, names))
    return tags


def read_exif(path: str | Path) -> dict[str, Any]:
    """Raw EXIF tags of a JPEG or TIFF file as ``{name: value}``; ``{}`` if there are none.

    Only the tags this package needs are decoded (make/model, focal, pixel dimensions, GPS).
    """
    try:
        with open(path, "rb") as f:
            head = f.read(4)
            if head[:2] in (b"II", b"MM"):  # TIFF: the whole file is the TIFF structure
                return _parse_tiff(head + f.read())
            if head[:2] != b"\xff\xd8":
                return {}
            f.seek(2)
            while True:
                marker = f.read(2)
                if len(marker) < 2 or marker[0] != 0xFF or marker[1] in (0xD9, 0xDA):
                    return {}  # image data reached without an APP1 Exif segment
                (length,) = struct.unpack(">H", f.read(2))
                data = f.read(length - 2)
                if marker[1] == 0xE1 and data.startswith(b"Exif\0\0"):
                    return _parse_tiff(data[6:])
    except (OSError, struct.error, ValueError):
        logger.debug("Could not parse EXIF of %s", path, exc_info=True)
    return {}


def app1_segment(jpeg: bytes) -> bytes:
    """The APP1 Exif segment (marker and length included) of a JPEG's bytes, b"" without one:
    what a re-encoded copy needs to keep its EXIF (insert it after the SOI marker)."""
    i = 2
    while i + 4 <= len(jpeg) and jpeg[i] == 0xFF and jpeg[i + 1] not in (0xD9, 0xDA):
        (length,) = struct.unpack(">H", jpeg[i + 2:i + 4])
        if jpeg[i + 1] == 0xE1 and jpeg[i + 4:i + 10] == b"Exif\0\0":
            return jpeg[i:i + 2 + length]
        i += 2 + length
    return b""


def _dms(value: Any) -> float | None:
    if isinstance(value, list) and len(value) == 3:
        d, m, s = value
        return d + m / 60.0 + s / 3600.0
    if isinstance(value, float):
        return value
    return None


def gps_from_tags(tags: dict[str, Any]) -> tuple[float, float, float | None] | None:
    """(lat deg, lon deg, alt m or None) from parsed tags; None if missing, NaN or exactly (0, 0).

    A missing altitude stays None; ``georef.fill_altitudes`` is the one rule that fills it.
    """
    lat, lon = _dms(tags.get("GPSLatitude")), _dms(tags.get("GPSLongitude"))
    if lat is None or lon is None or not (math.isfinite(lat) and math.isfinite(lon)):
        return None
    if lat == 0.0 and lon == 0.0:  # cameras without a fix write zeros
        return None
    if str(tags.get("GPSLatitudeRef", "N")).upper().startswith("S"):
        lat = -lat
    if str(tags.get("GPSLongitudeRef", "E")).upper().startswith("W"):
        lon = -lon
    alt = tags.get("GPSAltitude")
    alt = float(alt) if isinstance(alt, (int, float)) and math.isfinite(alt) else None
    ref = tags.get("GPSAltitudeRef", 0)
    if alt is not None and (ref[0] if isinstance(ref, list) and ref else ref) == 1:  # below sea level
        alt = -alt
    return (lat, lon, alt)


def read_gps(path: str | Path) -> tuple[float, float, float | None] | None:
    """GPS (lat, lon, alt) of one image, or None when it has no usable fix."""
    return gps_from_tags(read_exif(path))


def exif_pixel_size(tags: dict[str, Any]) -> tuple[int, int] | None:
    """The (width, height) the EXIF says the photo had when the tags were written."""
    for wk, hk in (("PixelXDimension", "PixelYDimension"), ("ImageWidth", "ImageLength")):
        w, h = tags.get(wk), tags.get(hk)
        if isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0:
            return w, h
    return None


def rescale_focal(focal_px: float, exif_size: tuple[int, int] | None,
                  file_size: tuple[int, int]) -> float:
    """Rescale a focal length in pixels computed from stale EXIF to the file's pixel size.

    ``exif_size`` and ``file_size`` are (width, height). Orientation is allowed to differ
    (a rotated export swaps them); sizes that are not a uniform resize are left alone.
    """
    if not exif_size:
        return focal_px
    ew, eh = exif_size
    fw, fh = file_size
    if (ew < eh) != (fw < fh):
        ew, eh = eh, ew
    sx, sy = fw / ew, fh / eh
    if abs(sx - sy) > 0.02 * max(sx, sy) or abs(sx - 1.0) < 1e-3:
        return focal_px  # not a plain resize (crop?) or not resized at all
    return focal_px * 0.5 * (sx + sy)


def _focal_plane_px(tags: dict[str, Any]) -> float | None:
    """Focal in pixels from FocalLength and the focal-plane resolution, at the pixel size the
    tags describe (``rescale_focal`` brings it to the file)."""
    fmm, res = tags.get("FocalLength"), tags.get("FocalPlaneXResolution")
    unit = tags.get("FocalPlaneResolutionUnit", 2)
    mm_per_unit = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}.get(unit)
    if (isinstance(fmm, (int, float)) and isinstance(res, (int, float)) and mm_per_unit
            and fmm > 0 and res > 0 and math.isfinite(fmm * res)):
        return float(fmm) * float(res) / mm_per_unit
    return None


@dataclass
class CameraPrior:
    """What EXIF tells about one photo's camera."""

    width: int
    height: int
    focal: float
    has_prior_focal: bool   # False: the 1.2*max(w, h) fallback
    make: str
    model: str
    rescaled: bool          # True: the focal-plane focal was rescaled for a resized photo
    focal_source: str = ""  # sensor | focal_plane | 35mm | fallback (``focal.focal_prior``)
    focal_rel_std: float = 0.0

    @property
    def key(self) -> tuple[str, str, int, int]:
        """Photos sharing this key share one camera in ``camera_mode='per-camera'``."""
        return (self.make, self.model, self.width, self.height)


def camera_prior(path: str | Path, camera_model: str = "SIMPLE_RADIAL",
                 tags: dict[str, Any] | None = None) -> CameraPrior:
    """Focal prior (``focal.focal_prior``) and pixel size of one photo.

    The size is what pycolmap reads (the raw pixel grid, EXIF orientation ignored), so the
    prior and COLMAP agree on the frame.
    """
    from .focal import focal_prior

    opts = pycolmap.ImageReaderOptions(camera_model=camera_model)
    cam = pycolmap.infer_camera_from_image(str(path), opts)
    width, height = int(cam.width), int(cam.height)
    tags = read_exif(path) if tags is None else tags
    make, model = str(tags.get("Make", "")), str(tags.get("Model", ""))
    plane = _focal_plane_px(tags)
    rescaled = False
    if plane:
        new = rescale_focal(plane, exif_pixel_size(tags), (width, height))
        rescaled, plane = abs(new - plane) > 1e-6 * plane, new
    prior = focal_prior(tags, width, height, plane)
    rescaled = rescaled and prior.source == "focal_plane"
    if not prior.known:
        logger.warning("%s: no focal length in EXIF; using %.0f px (1.2 x max side), "
                       "bundle adjustment will refine it.", Path(path).name, prior.focal)
    return CameraPrior(width, height, prior.focal, prior.known, make, model, rescaled,
                       prior.source, prior.rel_std)
