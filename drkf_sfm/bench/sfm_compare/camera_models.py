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


def convert(cam: pycolmap.Camera, model: str) -> pycolmap.Camera:
    """``cam`` (any model with f, cx, cy first) as ``model``, extra terms zero except k1."""
    new = pycolmap.Camera.create_from_model_name(cam.camera_id, model, cam.mean_focal_length(),
                                                 cam.width, cam.height)
    new.principal_point_x, new.principal_point_y = cam.principal_point_x, cam.principal_point_y
    src = dict(zip(cam.params_info.split(", "), cam.params))
    names = new.params_info.split(", ")
    key = "k1" if "k1" in names else ("k" if "k" in names else None)
    if key is not None:
        params = list(new.params)
        params[names.index(key)] = float(src.get("k1", src.get("k", 0.0)))
        new.params = params
    return new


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
