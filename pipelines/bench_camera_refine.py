"""The ``--camera-model auto`` refinement (one bundle adjustment under OPENCV) on a finished
model: time, reprojection error and lens per Ceres stopping rule.

    python pipelines/bench_camera_refine.py OUT/sparse/0 [--variants default ftol-1e-6 ...]

Each variant starts from the same model (``camera_model.refine``'s trial: every camera turned
into OPENCV with f, cx, cy and k1 carried over) and runs ``pycolmap.bundle_adjustment`` with
the solver settings named below (Ceres' ``solver_options``), all terms at once, or
``two-step``: ``camera_model.adjust_lens`` (the focal fixed first, then freed), as ``refine``
does since the focal slid on flat blocks; the table gives wall time, the
final reprojection error, fx, fy and k1 of the first camera and what ``camera_model.insane``
says of that lens (the check ``reconstruct`` applies before keeping it). Nothing is written.
"""

from __future__ import annotations

import argparse
import time

import drkf_sfm  # noqa: F401  (before pycolmap: see drkf_sfm/_zlib.py)
import pycolmap

from drkf_sfm.sfm.camera_model import REFINED_MODEL, adjust_lens, convert, insane
from drkf_sfm.sfm.database import set_colmap_verbosity

VARIANTS = {
    "default": {},
    "ftol-1e-6": {"function_tolerance": 1e-6},
    "ftol-1e-5": {"function_tolerance": 1e-5},
    "iter-30": {"max_num_iterations": 30},
    "two-step": None,  # camera_model.adjust_lens
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    args = ap.parse_args()
    set_colmap_verbosity(False)
    rec = pycolmap.Reconstruction(args.model)
    print(f"{args.model}: {rec.num_reg_images()} images, {rec.num_points3D()} points, "
          f"{rec.compute_mean_reprojection_error():.4f} px as mapped\n")
    print("| variant | wall s | reproj. error (px) | fx | fy | k1 | lens check |\n"
          "|---|---:|---:|---:|---:|---:|---|", flush=True)
    for name in args.variants:
        trial = pycolmap.Reconstruction(rec)
        for cid, cam in rec.cameras.items():
            trial.cameras[cid] = convert(cam, REFINED_MODEL)
        t0 = time.perf_counter()
        if VARIANTS[name] is None:
            adjust_lens(trial)
        else:
            opts = pycolmap.BundleAdjustmentOptions()
            opts.print_summary = False
            for key, value in VARIANTS[name].items():
                setattr(opts.ceres.solver_options, key, value)
            pycolmap.bundle_adjustment(trial, opts)
        wall = time.perf_counter() - t0
        cid, cam = next(iter(trial.cameras.items()))
        p = dict(zip(cam.params_info.split(", "), cam.params))
        why = insane(rec.cameras[cid], cam) or "sane"
        print(f"| {name} | {wall:.1f} | {trial.compute_mean_reprojection_error():.4f} | "
              f"{p['fx']:.2f} | {p['fy']:.2f} | {p['k1']:.5f} | {why} |", flush=True)


if __name__ == "__main__":
    main()
