"""drkf-sfm: rotation-robust learned local features (DRKF) and drone SfM on pycolmap."""

from ._zlib import bind_system_zlib

bind_system_zlib()  # before anything imports pycolmap: see _zlib.py

__version__ = "0.1.0"
