"""Shared test paths: the read-only ../shared folder beside the repository."""

import struct
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
SHARED = next((p / "shared" for p in _REPO.parents if (p / "shared" / "datasets").is_dir()),
              _REPO.parent / "shared")
CALITERRA = SHARED / "datasets" / "caliterra" / "images"


def exif_segment(jpeg: bytes) -> bytes:
    """The APP1 Exif segment (marker included) of a JPEG."""
    i = 2
    while i + 4 <= len(jpeg):
        (length,) = struct.unpack(">H", jpeg[i + 2:i + 4])
        if jpeg[i:i + 2] == b"\xff\xe1" and jpeg[i + 4:i + 10] == b"Exif\0\0":
            return jpeg[i:i + 2 + length]
        i += 2 + length
    raise AssertionError("no Exif segment")
