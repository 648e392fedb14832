"""drkf-sfm: rotation-robust learned local features (DRKF) and drone SfM on pycolmap."""

__version__ = "0.1.0"
