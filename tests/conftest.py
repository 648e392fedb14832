"""Shared test paths (the read-only ../shared folder beside the repository) and helpers."""

import importlib.util
import struct
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
SHARED = next((p / "shared" for p in _REPO.parents if (p / "shared" / "datasets").is_dir()),
              _REPO.parent / "shared")
CALITERRA = SHARED / "datasets" / "caliterra" / "images"


def load_pipeline(name: str):
    """Import ``pipelines/NAME.py`` (a script folder, not a package) as a module."""
    spec = importlib.util.spec_from_file_location(name, _REPO / "pipelines" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def exif_segment(jpeg: bytes) -> bytes:
    """The APP1 Exif segment (marker included) of a JPEG."""
    i = 2
    while i + 4 <= len(jpeg):
        (length,) = struct.unpack(">H", jpeg[i + 2:i + 4])
        if jpeg[i:i + 2] == b"\xff\xe1" and jpeg[i + 4:i + 10] == b"Exif\0\0":
            return jpeg[i:i + 2 + length]
        i += 2 + length
    raise AssertionError("no Exif segment")
