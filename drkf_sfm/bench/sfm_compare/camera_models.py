"""The camera-model study: bundle-adjust a finished model again under other camera models.

The same points, images and observations, each camera replaced by the given model (focal
length, principal point and k1 carried over, every other distortion term starting at zero),
then one global ``pycolmap.bundle_adjustment`` with COLMAP's defaults (principal point fixed).
A lower reprojection error at the same observations means the model explains the lens better,
not that observations were dropped. How ``reconstruct``'s default camera model was chosen
(``pipelines/camera_model_ba.py``).
"""

from __future__ import annotations

from pathlib import Path

import pycolmap

from ...sfm.camera_model import convert


def rerun(model_dir: Path, model: str
          ) -> tuple[float, float, list[float], pycolmap.Reconstruction]:
    """(error before, error after, the camera's parameters, the model) under ``model``."""
    rec = pycolmap.Reconstruction(str(model_dir))
    for cid, cam in list(rec.cameras.items()):
        rec.cameras[cid] = convert(cam, model)
    before = rec.compute_mean_reprojection_error()
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    pycolmap.bundle_adjustment(rec, opts)
    params = [float(p) for p in next(iter(rec.cameras.values())).params]
    return before, rec.compute_mean_reprojection_error(), params, rec
