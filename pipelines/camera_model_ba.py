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
The study is ``drkf_sfm.bench.sfm_compare.camera_models``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import drkf_sfm  # noqa: F401  (before pycolmap: see drkf_sfm/_zlib.py)
import pycolmap

from drkf_sfm.bench.sfm_compare.camera_models import rerun
from drkf_sfm.bench.tables import camera_model_header, camera_model_row
from drkf_sfm.sfm.database import CAMERA_MODELS, set_colmap_verbosity
from drkf_sfm.sfm.georef import centre_agreement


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
    print(camera_model_header(other is not None))
    for m in models:
        before, after, params, rec = rerun(args.model, m)
        agreement = centre_agreement(other, rec) if other is not None else None
        print(camera_model_row(m, before, after, params, other is not None, agreement), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
