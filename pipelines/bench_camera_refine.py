"""The ``--camera-model auto`` refinement (one bundle adjustment under OPENCV) on a finished
model: time, reprojection error and lens per Ceres stopping rule.

    python pipelines/bench_camera_refine.py OUT/sparse/0 [--variants default ftol-1e-6 ...]

Each variant starts from the same model (``camera_model.refine``'s trial: every camera turned
into OPENCV with f, cx, cy and k1 carried over) and runs ``pycolmap.bundle_adjustment`` with
the solver settings named below (Ceres' ``solver_options``), all terms at once, or
``two-step``: ``camera_model.adjust_lens`` (the focal fixed first, then freed), as ``refine``
does since the focal slid on flat blocks; the table gives wall time, the
final reprojection error, fx, fy and k1 of the first camera and what ``camera_model.insane``
says of that lens (the check ``reconstruct`` applies before keeping it). ``refine`` runs
``camera_model.refine`` as ``reconstruct`` does (``--focal-held``: after a mapping that held the
focal) and gives the model it keeps. With ``--truth`` (a simulated survey's truth.json) the
table adds the position and rotation errors against the truth and the ground distance (the
median depth of each 20th photo's points, at the scale of the similarity onto the truth; the
measure of focal length trading against depth). Nothing is written.

A model mapped with the focal held at its EXIF prior, to start from (the package's own call)::

    python -c "import drkf_sfm; from drkf_sfm.sfm import mapping; mapping.run_mapping(
        'DB', 'IMAGES', 'OUT/held/sparse/0', hold_focal=True, mapper='incremental')"
"""

from __future__ import annotations

import argparse
import time

import drkf_sfm  # noqa: F401  (before pycolmap: see drkf_sfm/_zlib.py)
import numpy as np
import pycolmap

from drkf_sfm.sfm.camera_model import REFINED_MODEL, adjust_lens, convert, insane, refine
from drkf_sfm.sim import pose_errors
from drkf_sfm.sfm.database import set_colmap_verbosity

VARIANTS = {
    "default": {},
    "ftol-1e-6": {"function_tolerance": 1e-6},
    "ftol-1e-5": {"function_tolerance": 1e-5},
    "iter-30": {"max_num_iterations": 30},
    "two-step": None,  # camera_model.adjust_lens
    "refine": None,  # camera_model.refine, the model it keeps
}


def ground_distance(rec: pycolmap.Reconstruction, scale: float) -> float:
    """Median over each 20th photo of its points' median depth, times ``scale``."""
    depths = []
    for k, im in enumerate(sorted(rec.images.values(), key=lambda i: i.name)):
        if k % 20 or not im.has_pose:
            continue
        xyz = np.array([rec.points3D[p.point3D_id].xyz for p in im.points2D if p.has_point3D()])
        if len(xyz):
            T = im.cam_from_world()
            depths.append(np.median((xyz @ T.rotation.matrix().T + T.translation)[:, 2]))
    return float(np.median(depths)) * scale


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    ap.add_argument("--truth", help="truth.json of the simulated survey the model is of")
    ap.add_argument("--focal-held", action="store_true",
                    help="refine: the model was mapped with the focal held at its EXIF prior")
    args = ap.parse_args()
    set_colmap_verbosity(False)
    rec = pycolmap.Reconstruction(args.model)
    print(f"{args.model}: {rec.num_reg_images()} images, {rec.num_points3D()} points, "
          f"{rec.compute_mean_reprojection_error():.4f} px as mapped\n")
    extra = (" position median / max (m) | rotation median / max (deg) | ground (m) |"
             if args.truth else "")
    print(f"| variant | wall s | reproj. error (px) | fx | fy | k1 | lens check |{extra}\n"
          f"|---|---:|---:|---:|---:|---:|---|{'---|---|---:|' if args.truth else ''}", flush=True)
    for name in ["as mapped"] * bool(args.truth) + args.variants:
        trial, why = pycolmap.Reconstruction(rec), None
        t0 = time.perf_counter()
        if name == "refine":
            trial, decision = refine(rec, focal_held=args.focal_held)
            why = f"kept {decision['kept']}: {decision['reason']}"
        elif name != "as mapped":
            for cid, cam in rec.cameras.items():
                trial.cameras[cid] = convert(cam, REFINED_MODEL)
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
        fx, fy = p.get("fx", p.get("f")), p.get("fy", p.get("f"))
        k1 = f"{p['k1']:.5f}" if "k1" in p else "-"
        why = why or (insane(rec.cameras[cid], cam) or "sane" if name != "as mapped" else "-")
        row = (f"| {name} | {wall:.1f} | {trial.compute_mean_reprojection_error():.4f} | "
               f"{fx:.2f} | {fy:.2f} | {k1} | {why} |")
        if args.truth:
            e = pose_errors(trial, args.truth)
            row += (f" {e['position_m']['median']:.3f} / {e['position_m']['max']:.3f} |"
                    f" {e['rotation_deg']['median']:.3f} / {e['rotation_deg']['max']:.3f} |"
                    f" {ground_distance(trial, e['sim3_scale']):.1f} |")
        print(row, flush=True)


if __name__ == "__main__":
    main()
