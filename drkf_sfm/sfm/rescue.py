"""A second mapping pass for the photos the first one left out, as COLMAP users do by hand.

When the incremental mapper leaves photos unregistered, or splits the survey into several
models, mapping continues from the largest model (pycolmap's ``incremental_mapping`` with
``input_path``) under relaxed registration thresholds (``RELAXED``), so photos of the smaller
models and photos with few matches join it where their matches allow. pycolmap 4 exposes no
model merger; continuing the largest model is how the photos of a split survey end up in one
model. The second model is kept only when it registers more photos and its mean reprojection
error is at most ``MAX_ERROR_RISE`` times the first's; otherwise the first stays. When the
first pass builds no model at all, mapping is tried once more with a relaxed initial pair
(``RELAXED_INIT``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable, Mapping

import pycolmap

logger = logging.getLogger(__name__)

# COLMAP's defaults in brackets; each relaxation lets a photo with fewer or noisier
# correspondences register, and bundle adjustment and the error check still guard the model.
RELAXED: dict[str, Any] = {
    "min_num_matches": 10,                      # [15] verified pairs with 10-14 inliers count
    "mapper.abs_pose_min_num_inliers": 15,      # [30]
    "mapper.abs_pose_min_inlier_ratio": 0.15,   # [0.25]
    "mapper.max_reg_trials": 6,                 # [3]
    "mapper.init_min_num_inliers": 50,          # [100] for a new model among the leftovers
    # [True] COLMAP 4 registers a photo that fails 2D-3D from its 2D-2D matches instead; under
    # these thresholds that spent 6 s a try on a lewis 8-photo subset's one far-off photo and
    # registered nothing (the whole map stage 46 s against pycolmap's 13 s), and its
    # registrations are the ones least held by the model
    "structure_less_registration_fallback": False,
}
MAX_ERROR_RISE = 1.05
# When the first pass finds no initial pair at all. COLMAP relaxes its initial pair twice
# itself (16 -> 8 -> 4 degrees of triangulation, 100 -> 25 inliers); a few close photos of one
# spot can still see the ground under less (4 neighbouring lewis photos at full size: 0
# registered by ours and by pycolmap's SIFT pipeline, although every pair verifies with
# thousands of matches; 4 of 4 when COLMAP's relaxation starts here and goes down to 1 degree).
# Bundle adjustment with the GPS priors still holds the model.
RELAXED_INIT: dict[str, Any] = {
    "mapper.init_min_tri_angle": 4.0,           # [16] degrees
    "mapper.init_min_num_inliers": 50,          # [100]
}


def summary(rec: pycolmap.Reconstruction) -> dict[str, Any]:
    return {"registered": rec.num_reg_images(), "points": rec.num_points3D(),
            "reprojection_error_px": round(rec.compute_mean_reprojection_error(), 4)}


def second_pass(first: pycolmap.Reconstruction, first_dir: Path, work: Path,
                run: Callable[[Path, Mapping[str, Any], Path], dict],
                options: Mapping[str, Any]) -> tuple[pycolmap.Reconstruction, dict[str, Any]]:
    """Continue mapping from ``first`` (written in ``first_dir``) with relaxed thresholds.

    ``run(work, options, input_path)`` runs the incremental mapper and returns its models;
    the user's own ``options`` win over ``RELAXED``. Returns the model to keep and the
    decision for ``report.json``.
    """
    before = summary(first)
    models = run(work, {**RELAXED, **options}, first_dir) or {}
    models = [m for m in models.values() if m.num_reg_images() > 0]
    decision: dict[str, Any] = {"tried": True, "relaxed": RELAXED, "first": before}
    if not models:
        decision.update(kept="first", reason="the second pass built no model")
        return first, decision
    first_ids = set(first.reg_image_ids())
    # the continued model is the one that holds the first one's photos
    second = max(models, key=lambda m: (len(first_ids & set(m.reg_image_ids())), m.num_reg_images()))
    after = summary(second)
    decision["second"] = after
    limit = before["reprojection_error_px"] * MAX_ERROR_RISE
    if after["registered"] <= before["registered"]:
        decision.update(kept="first", reason="the second pass registered no more photos")
    elif after["reprojection_error_px"] > limit:
        decision.update(kept="first", reason=f"the second pass raised the reprojection error to "
                        f"{after['reprojection_error_px']:.3f} px (limit {limit:.3f})")
    else:
        decision.update(kept="second", reason=f"{after['registered'] - before['registered']} more "
                        f"photos registered at {after['reprojection_error_px']:.3f} px")
    logger.info("[map] second pass: %d -> %d photos registered; kept the %s model (%s)",
                before["registered"], after["registered"], decision["kept"], decision["reason"])
    return (second if decision["kept"] == "second" else first), decision
