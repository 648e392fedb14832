"""Bundle-adjust a finished model again under other camera models; print the reprojection error.

    python pipelines/camera_model_ba.py OUT/sparse/0 [--models SIMPLE_RADIAL,RADIAL,OPENCV]
                                        [--against OTHER/sparse/0]

How the default camera model of ``reconstruct`` was chosen: the same points, images and
observations, each camera replaced by the given model (focal length, principal point and k1
carried over, every other distortion term starting at zero), then one global
``pycolmap.bundle_adjustment`` with COLMAP's defaults (principal point fixed). A lower error at
the same observations means the model explains the lens better, not that observations were
dropped. ``--against`` adds the camera-centre distance (after a least-squares Sim3) to another
model of the same photos, to see whether a lens model changes the shape. Nothing is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pycolmap

from drkf_sfm.sfm.database import CAMERA_MODELS, set_colmap_verbosity
from drkf_sfm.sfm.georef import centre_agreement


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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", type=Path, help="a COLMAP model folder (e.g. OUT/sparse/0)")
    p.add_argument("--models", default="SIMPLE_RADIAL,RADIAL,OPENCV")
    p.add_argument("--against", type=Path, default=None,
                   help="another model of the same photos: camera-centre agreement after a Sim3")
    args = p.parse_args(argv)
    for folder in (args.model, args.against):
        if folder is not None and not (folder / "images.bin").is_file() \
                and not (folder / "images.txt").is_file():
            print(f"camera_model_ba: error: {folder} is not a COLMAP model folder",
                  file=sys.stderr)
            return 2
    other = pycolmap.Reconstruction(str(args.against)) if args.against else None
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    bad = [m for m in models if m not in CAMERA_MODELS]
    if bad:
        print(f"camera_model_ba: error: unknown model {bad[0]} ({', '.join(CAMERA_MODELS)})",
              file=sys.stderr)
        return 2
    set_colmap_verbosity(False)
    extra = " centres vs --against: median / max (m), scale |" if other else ""
    print("| camera model | mean reprojection error before / after BA (px) | parameters |" + extra)
    print("|---|---|---|" + ("---|" if other else ""))
    for m in models:
        before, after, params, rec = rerun(args.model, m)
        line = f"| {m} | {before:.3f} / {after:.3f} | {', '.join(f'{v:.5g}' for v in params)} |"
        if other is not None:
            a = centre_agreement(other, rec)
            line += (" - |" if a is None else
                     f" {a['median_m']:.2f} / {a['max_m']:.2f}, {a['scale']:.4f} |")
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
