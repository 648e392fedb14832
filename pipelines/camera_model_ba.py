"""Bundle-adjust a finished model again under other camera models; print the reprojection error.

    python pipelines/camera_model_ba.py OUT/sparse/0 [--models SIMPLE_RADIAL,RADIAL,OPENCV]

How the default camera model of ``reconstruct`` was chosen: the same points, images and
observations, each camera replaced by the given model (focal length, principal point and k1
carried over, every other distortion term starting at zero), then one global
``pycolmap.bundle_adjustment`` with COLMAP's defaults (principal point fixed). A lower error at
the same observations means the model explains the lens better, not that observations were
dropped. Nothing is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pycolmap

from drkf_sfm.sfm.database import CAMERA_MODELS, set_colmap_verbosity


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


def rerun(model_dir: Path, model: str) -> tuple[float, float, list[float]]:
    """(mean reprojection error before, after, the camera's parameters) under ``model``."""
    rec = pycolmap.Reconstruction(str(model_dir))
    for cid, cam in list(rec.cameras.items()):
        rec.cameras[cid] = convert(cam, model)
    before = rec.compute_mean_reprojection_error()
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    pycolmap.bundle_adjustment(rec, opts)
    params = [float(p) for p in next(iter(rec.cameras.values())).params]
    return before, rec.compute_mean_reprojection_error(), params


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", type=Path, help="a COLMAP model folder (e.g. OUT/sparse/0)")
    p.add_argument("--models", default="SIMPLE_RADIAL,RADIAL,OPENCV")
    args = p.parse_args(argv)
    if not (args.model / "images.bin").is_file() and not (args.model / "images.txt").is_file():
        print(f"camera_model_ba: error: {args.model} is not a COLMAP model folder", file=sys.stderr)
        return 2
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    bad = [m for m in models if m not in CAMERA_MODELS]
    if bad:
        print(f"camera_model_ba: error: unknown model {bad[0]} ({', '.join(CAMERA_MODELS)})",
              file=sys.stderr)
        return 2
    set_colmap_verbosity(False)
    print("| camera model | mean reprojection error before / after BA (px) | parameters |")
    print("|---|---|---|")
    for m in models:
        before, after, params = rerun(args.model, m)
        print(f"| {m} | {before:.3f} / {after:.3f} | {', '.join(f'{v:.5g}' for v in params)} |",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
