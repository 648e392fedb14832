"""A minimal EXIF (APP1) writer: make, model, pixel size, focal length, focal-plane
resolution, capture time and GPS, the tags ``sfm.exif`` and COLMAP read. Written by hand (little-endian
TIFF) so that the simulator needs no imaging library beyond OpenCV's JPEG encoder, and so the
bytes are exactly reproducible for a seed.
"""

from __future__ import annotations

import math
import struct
from datetime import datetime, timedelta
from fractions import Fraction

_BYTE, _ASCII, _SHORT, _LONG, _RATIONAL = 1, 2, 3, 4, 5
# capture times are written as seconds after this (local time, as cameras write it)
EPOCH = datetime(2026, 6, 1, 10, 0, 0)


def _rational(value: float, denominator: int = 1_000_000) -> tuple[int, int]:
    f = Fraction(value).limit_denominator(denominator)
    return f.numerator, f.denominator


def _dms(deg: float) -> list[tuple[int, int]]:
    """Degrees as EXIF degrees, minutes, seconds (seconds to 1e-6 s, about 0.03 mm)."""
    deg = abs(deg)
    d = int(deg)
    m = int((deg - d) * 60)
    s = (deg - d - m / 60) * 3600
    return [(d, 1), (m, 1), (int(round(s * 1_000_000)), 1_000_000)]


def _ifd(entries: list[tuple[int, int, object]], offset: int) -> tuple[bytes, bytes]:
    """(directory, data area) of one IFD placed at ``offset`` in the TIFF block; the data
    area follows the directory immediately."""
    entries = sorted(entries)
    dir_size = 2 + 12 * len(entries) + 4
    data = b""
    out = struct.pack("<H", len(entries))
    for tag, typ, value in entries:
        if typ == _BYTE:
            raw, count = bytes([value]), 1
        elif typ == _ASCII:
            raw, count = value.encode("ascii") + b"\0", len(value) + 1
        elif typ == _SHORT:
            vals = value if isinstance(value, list) else [value]
            raw, count = struct.pack(f"<{len(vals)}H", *vals), len(vals)
        elif typ == _LONG:
            vals = value if isinstance(value, list) else [value]
            raw, count = struct.pack(f"<{len(vals)}I", *vals), len(vals)
        else:
            vals = value if isinstance(value, list) else [value]
            raw = b"".join(struct.pack("<II", *v) for v in vals)
            count = len(vals)
        if len(raw) <= 4:
            out += struct.pack("<HHI", tag, typ, count) + raw.ljust(4, b"\0")
        else:
            out += struct.pack("<HHII", tag, typ, count, offset + dir_size + len(data))
            data += raw + (b"\0" if len(raw) % 2 else b"")
    return out + struct.pack("<I", 0), data


def _time_tags(time_s: float | None) -> list[tuple[int, int, object]]:
    if time_s is None:
        return []
    ms = int(round(time_s * 1000))
    stamp = EPOCH + timedelta(milliseconds=ms - ms % 1000)
    return [(0x9003, _ASCII, stamp.strftime("%Y:%m:%d %H:%M:%S")),
            (0x9291, _ASCII, f"{ms % 1000:03d}")]


def exif_app1(make: str, model: str, width: int, height: int, focal_mm: float,
              focal_plane_res_per_cm: float, lat: float, lon: float, alt: float,
              time_s: float | None = None) -> bytes:
    """The APP1 segment (marker and length included) of one photo; ``time_s``: its capture
    time, seconds after ``EPOCH`` (DateTimeOriginal and SubSecTimeOriginal, in ms)."""
    if not all(math.isfinite(v) for v in (focal_mm, focal_plane_res_per_cm, lat, lon, alt)):
        raise ValueError("EXIF values must be finite")
    # Layout: header | IFD0 | ExifIFD | GPSIFD, each IFD with its data right after it.
    ifd0_at = 8

    def build(exif_at: int, gps_at: int) -> tuple[bytes, bytes, bytes]:
        ifd0 = _ifd([(0x010F, _ASCII, make), (0x0110, _ASCII, model),
                     (0x0100, _LONG, width), (0x0101, _LONG, height),
                     (0x8769, _LONG, exif_at), (0x8825, _LONG, gps_at)], ifd0_at)
        exif = _ifd([(0x920A, _RATIONAL, _rational(focal_mm)),
                     (0xA002, _LONG, width), (0xA003, _LONG, height),
                     (0xA20E, _RATIONAL, _rational(focal_plane_res_per_cm)),
                     (0xA20F, _RATIONAL, _rational(focal_plane_res_per_cm)),
                     (0xA210, _SHORT, 3),  # 3: per centimetre (EXIF standard unit)
                     *_time_tags(time_s)], exif_at)
        gps = _ifd([
            (0x0001, _ASCII, "N" if lat >= 0 else "S"), (0x0002, _RATIONAL, _dms(lat)),
            (0x0003, _ASCII, "E" if lon >= 0 else "W"), (0x0004, _RATIONAL, _dms(lon)),
            (0x0005, _BYTE, 0 if alt >= 0 else 1), (0x0006, _RATIONAL, _rational(abs(alt), 10000))], gps_at)
        return b"".join(ifd0), b"".join(exif), b"".join(gps)

    # two passes: the sizes do not depend on the offsets, so the second pass is final
    a, b, _ = build(0, 0)
    exif_at = ifd0_at + len(a)
    gps_at = exif_at + len(b)
    a, b, c = build(exif_at, gps_at)
    tiff = b"II*\0" + struct.pack("<I", ifd0_at) + a + b + c
    payload = b"Exif\0\0" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def insert_app1(jpeg: bytes, app1: bytes) -> bytes:
    """The JPEG with ``app1`` right after its SOI marker (where EXIF readers look first)."""
    if jpeg[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG")
    return jpeg[:2] + app1 + jpeg[2:]

