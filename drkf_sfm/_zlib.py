"""Bind the system zlib to itself before pycolmap is loaded.

pycolmap's wheel (4.2) carries its own zlib inside ``_core.so`` and exports its symbols. When
the system ``libz.so.1`` is loaded or first called after that (Pillow, OpenCV and h5py all use
it), the dynamic linker binds libz's internal calls (``deflateReset``, ``inflateReset2``, ...)
to pycolmap's copies, whose stream state has another layout: writing a PNG then overwrites
heap memory, and glibc aborts the process later ("corrupted size vs. prev_size"; found with
valgrind on a full-survey run). Loading libz with ``RTLD_NOW`` first resolves every one of its
references to itself, so the order of later imports no longer matters. It is not made global:
pycolmap's own calls must keep going to its own copy.

This only helps if it runs before ``import pycolmap``, hence its place in
``drkf_sfm/__init__``; a program that imports pycolmap before drkf_sfm gets a warning.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import warnings
import zlib


def bind_system_zlib() -> bool:
    """Load and fully relocate the system zlib now; False if it cannot be found or loaded."""
    if not sys.platform.startswith("linux"):
        return False  # the interposition is an ELF dynamic-linking effect
    if "pycolmap" in sys.modules:
        warnings.warn("pycolmap was imported before drkf_sfm: import drkf_sfm first, or Pillow "
                      "and OpenCV may call pycolmap's bundled zlib and corrupt the heap "
                      "(see drkf_sfm/_zlib.py)", RuntimeWarning, stacklevel=3)
    zlib.decompress(zlib.compress(b"drkf" * 64))  # CPython's zlib module loads libz.so.1
    # the soname first: it is the library just loaded (find_library runs ldconfig, a process)
    return _load_now("libz.so.1") or _load_now(ctypes.util.find_library("z"))


def _load_now(name: str | None) -> bool:
    if not name:
        return False
    try:
        ctypes.CDLL(name, mode=os.RTLD_NOW | os.RTLD_LOCAL)
    except OSError:
        return False
    return True
