"""The camera model, safe by construction: map with one focal length, then free the lens.

``OPENCV`` (two focal lengths, k1 k2 p1 p2) fits a real lens better, but with few photos or
flat ground bundle adjustment trades its terms against each other and the mapper registers
fewer photos (fx/fy running to 2-5x the prior). So ``reconstruct --camera-model auto`` maps with
``SIMPLE_RADIAL`` (one focal from the EXIF prior, one radial term) and then bundle-adjusts the
finished model once more under ``OPENCV`` (``convert``: focal, principal point and k1 carried
over; the lens fitted before the focal is freed), keeping it only when the model is well
constrained, the result is physically sane and it lowers the error by ``MIN_LENS_GAIN``;
otherwise the SIMPLE_RADIAL model stays. Either way as many photos register as with
SIMPLE_RADIAL, and ``report.json`` says which model was kept and why. Where the mapper held the
focal at its EXIF prior (``mapping.FIXED_FOCAL``, or a user's mapper options held the lens) this
refinement is the first to free it: when OPENCV is not kept, SIMPLE_RADIAL's own focal and k
are freed and kept under the same rules.
"""

from __future__ import annotations

import logging
import math
from typing import Any, Callable, Mapping

import pycolmap

from ..errors import UserError
from .mapping import FOCAL_OPTION, user_focal_choice

logger = logging.getLogger(__name__)

AUTO = "auto"
MAPPING_MODEL = "SIMPLE_RADIAL"
REFINED_MODEL = "OPENCV"
# when the lens terms are well constrained
MIN_IMAGES, MIN_POINTS = 8, 1000
# when the refined lens is physically sane
MAX_ASPECT = 0.01  # |fx / fy - 1|
MAX_FOCAL_CHANGE = 0.05  # relative to the SIMPLE_RADIAL focal
# When the mapper held the focal at its EXIF prior (``mapping.FIXED_FOCAL``) the refinement is
# the first adjustment to free it, so it may move as far as an EXIF focal can be off
MAX_HELD_FOCAL_CHANGE = 0.10
# OPENCV's extra terms must lower the reprojection error by this fraction, against the model
# adjusted as mapped (``adjust_poses``), to be kept: on simulated distortion-free blocks (100
# to 1,000 photos) they buy nothing, and an unneeded distortion fit, adjusted without the GPS
# priors, bends a flat block (100 photos: rotations 0.04 -> 0.72 degrees); on caliterra and
# seneca the lens buys 9.6 % and 4.4 % (docs/results.md, "Camera refinement").
MIN_LENS_GAIN = 0.01
MAX_RADIAL = 0.5  # |k1|, |k2| of a survey lens at normalised image coordinates
MAX_TANGENTIAL = 0.01  # |p1|, |p2|
# Stop the refinement when an iteration lowers the cost by less than this fraction. Ceres'
# default (0: run to the gradient tolerance or 100 iterations) gives the same error and lens
# to 4 decimals in 3-4x the time (caliterra, seneca: docs/results.md "Scale"), and the time
# grows with the survey: a 2,000-photo model was still refining after 17 minutes.
FUNCTION_TOLERANCE = 1e-6


def convert(cam: pycolmap.Camera, model: str) -> pycolmap.Camera:
    """``cam`` (any model with f, cx, cy first) as ``model``, extra terms zero except k1."""
    new = pycolmap.Camera.create_from_model_name(cam.camera_id, model, cam.mean_focal_length(),
                                                 cam.width, cam.height)
    new.principal_point_x, new.principal_point_y = cam.principal_point_x, cam.principal_point_y
    new.has_prior_focal_length = cam.has_prior_focal_length
    src = dict(zip(cam.params_info.split(", "), cam.params))
    names = new.params_info.split(", ")
    key = "k1" if "k1" in names else ("k" if "k" in names else None)
    if key is not None:
        params = list(new.params)
        params[names.index(key)] = float(src.get("k1", src.get("k", 0.0)))
        new.params = params
    return new


def _params(cam: pycolmap.Camera) -> dict[str, float]:
    return {k: float(v) for k, v in zip(cam.params_info.split(", "), cam.params)}


def insane(before: pycolmap.Camera, after: pycolmap.Camera,
           max_focal_change: float = MAX_FOCAL_CHANGE) -> str | None:
    """Why a refined camera (OPENCV, or any model with f first) is not physically plausible
    (None if it is)."""
    p = _params(after)
    f0 = before.mean_focal_length()
    if "fx" in p and abs(p["fx"] / p["fy"] - 1) > MAX_ASPECT:
        return f"fx/fy = {p['fx'] / p['fy']:.3f}"
    if abs(after.mean_focal_length() / f0 - 1) > max_focal_change:
        return f"focal moved from {f0:.0f} to {after.mean_focal_length():.0f} px"
    radial = {k: p[k] for k in ("k", "k1", "k2") if k in p}
    if radial and max(map(abs, radial.values())) > MAX_RADIAL:
        return "radial terms " + ", ".join(f"{k} {v:.3f}" for k, v in radial.items())
    if max(abs(p.get("p1", 0.0)), abs(p.get("p2", 0.0))) > MAX_TANGENTIAL:
        return f"tangential terms p1 {p['p1']:.4f}, p2 {p['p2']:.4f}"
    return None


def adjustment_options(function_tolerance: float) -> pycolmap.BundleAdjustmentOptions:
    """Bundle-adjustment options of the lens and focal trials: quiet, stopping at ``function_tolerance``."""
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    opts.ceres.solver_options.function_tolerance = function_tolerance
    return opts


# an adjustment of poses and points that ends above this many times the error it started from
# has diverged (it can only lower the squared error it minimises, up to robust-loss effects)
DIVERGED_FACTOR = 2.0


def adjust_poses(rec: pycolmap.Reconstruction) -> None:
    """Bundle-adjust poses and points of ``rec`` in place, every camera as it is: the model as
    mapped, adjusted as a whole (a hierarchical merge never was), so that the lens trial is
    judged against it and not credited with the joint adjustment."""
    opts = adjustment_options(FUNCTION_TOLERANCE)
    opts.refine_focal_length = opts.refine_extra_params = opts.refine_principal_point = False
    pycolmap.bundle_adjustment(rec, opts)


def adjust_lens(trial: pycolmap.Reconstruction,
                function_tolerance: float = FUNCTION_TOLERANCE) -> None:
    """Bundle-adjust ``trial`` in place in two steps: every term but the focal lengths, then
    everything. In one step, over flat ground, the focal slides along the valley where it
    trades against depth and the new distortion terms: a 500-photo simulated block at its
    exact EXIF focal came out at 1.08x, its ground 8 m too far, at the same error (0.2293 px).
    With the distortion fitted first the focal stays where the images put it (there: exact);
    on caliterra both end at the same lens (docs/results.md, "Camera refinement")."""
    opts = adjustment_options(function_tolerance)
    opts.refine_focal_length = False
    pycolmap.bundle_adjustment(trial, opts)
    opts.refine_focal_length = True
    pycolmap.bundle_adjustment(trial, opts)


def _lens_trial(rec: pycolmap.Reconstruction, model: str | None, before: float, name: str,
                focal_held: bool, decision: dict[str, Any]
                ) -> tuple[pycolmap.Reconstruction, str | None]:
    """``rec`` with its lens freed under ``model`` (None: each camera's own model) and
    adjusted (``adjust_lens``), and why it is not to be kept (None: keep it). Its error goes to
    ``decision["reprojection_error_px"][name]``; a plausible lens that pays for itself but
    moves a held focal beyond ``MAX_HELD_FOCAL_CHANGE`` sets ``decision["warning"]``."""
    trial = pycolmap.Reconstruction(rec)
    old = {cid: cam for cid, cam in rec.cameras.items()}
    for cid, cam in old.items():
        trial.cameras[cid] = convert(cam, model or cam.model.name)
    adjust_lens(trial)
    after = trial.compute_mean_reprojection_error()
    gain = 1 - after / before
    decision["reprojection_error_px"][name] = round(after, 4)
    limit = MAX_HELD_FOCAL_CHANGE if focal_held else MAX_FOCAL_CHANGE
    for cid, cam in trial.cameras.items():
        why = insane(old[cid], cam, limit)
        if why:
            change = cam.mean_focal_length() / old[cid].mean_focal_length() - 1
            # evidence against the EXIF focal only from an otherwise plausible lens: a
            # degenerate trial (fx/fy or distortion off, as on a small flat block) says nothing
            if (focal_held and gain >= MIN_LENS_GAIN
                    and insane(old[cid], cam, float("inf")) is None):
                decision["focal_change"] = round(change, 4)
                decision["warning"] = (
                    f"camera {cid}: mapped at its EXIF focal of {old[cid].mean_focal_length():.0f}"
                    f" px, the lens refinement moved it to {cam.mean_focal_length():.0f} px "
                    f"({change:+.0%}). The EXIF focal may be wrong (or the ground too flat to "
                    f"tell): map again with --mapper-option ba_refine_focal_length=true")
            return trial, f"camera {cid}: {why}, not a plausible lens"
    if gain < MIN_LENS_GAIN or trial.num_reg_images() < rec.num_reg_images():
        return trial, (f"{name} lowered the reprojection error by {max(gain, 0):.1%} "
                       f"({before:.3f} -> {after:.3f} px; needs {MIN_LENS_GAIN:.0%}): "
                       "its extra lens terms would fit noise")
    return trial, None


def mapped_models(rec: pycolmap.Reconstruction) -> str:
    """The camera model(s) ``rec`` was mapped with: the database's (SIMPLE_RADIAL under
    ``--camera-model auto``; ``map`` takes any), e.g. ``SIMPLE_RADIAL``."""
    return "/".join(sorted({cam.model.name for cam in rec.cameras.values()})) or MAPPING_MODEL


def refine(rec: pycolmap.Reconstruction, model: str = REFINED_MODEL, focal_held: bool = False
           ) -> tuple[pycolmap.Reconstruction, dict[str, Any]]:
    """``rec`` bundle-adjusted under ``model`` if that is well constrained, sane and lowers
    the error by ``MIN_LENS_GAIN``; else ``rec`` adjusted as mapped (``adjust_poses``), or
    ``rec`` itself when too small to refine. Returns (model to keep, decision for
    report.json). ``focal_held``: the mapper kept the focal at its EXIF prior
    (``mapping.FIXED_FOCAL``), so where ``model`` is not kept the mapped model's own focal and
    terms are freed and kept under the same rules (the focal may move
    ``MAX_HELD_FOCAL_CHANGE``); when a lens that pays for itself wants more, the decision
    carries a ``warning``."""
    mapped = mapped_models(rec)
    decision: dict[str, Any] = {"mapped_with": mapped, "tried": model, "kept": mapped}
    n_img, n_pts = rec.num_reg_images(), rec.num_points3D()
    if n_img < MIN_IMAGES or n_pts < MIN_POINTS:
        decision["reason"] = (f"{n_img} registered photos and {n_pts} points are too few to "
                              f"constrain {model}'s lens terms (needs {MIN_IMAGES} and {MIN_POINTS})")
        return rec, decision
    as_mapped = rec.compute_mean_reprojection_error()
    adjusted = pycolmap.Reconstruction(rec)
    adjust_poses(adjusted)
    before = adjusted.compute_mean_reprojection_error()
    if not math.isfinite(before) or before > DIVERGED_FACTOR * as_mapped:
        # seen on a 12-photo block: a point pushed to a camera's plane, 1e150 px mean error;
        # the model as mapped is the reference then
        decision["poses_adjustment"] = (f"diverged ({before:.3g} px against {as_mapped:.3f} "
                                        "as mapped): the model as mapped is the reference")
        before, rec = as_mapped, pycolmap.Reconstruction(rec)
    else:
        rec = adjusted
    decision.update(as_mapped_px=round(as_mapped, 4),
                    reprojection_error_px={mapped: round(before, 4)})
    trial, why = _lens_trial(rec, model, before, model, focal_held, decision)
    if why is None:
        after = trial.compute_mean_reprojection_error()
        decision.update(kept=model, reason=f"well constrained and sane; reprojection error "
                                           f"{before:.3f} -> {after:.3f} px")
        return trial, decision
    decision["reason"] = why
    if "warning" in decision or not focal_held or mapped == model:
        return rec, decision
    # the mapper held this focal: no adjustment has freed it yet
    freed = f"{mapped} freed"
    decision["tried"] = f"{model}, then {freed}"
    own, why_own = _lens_trial(rec, None, before, freed, focal_held, decision)
    if why_own is None:
        after = own.compute_mean_reprojection_error()
        decision.update(kept=mapped, reason=f"{why}; {freed}: well constrained and sane, "
                                            f"reprojection error {before:.3f} -> {after:.3f} px")
        return own, decision
    decision["reason"] = f"{why}; {why_own}"
    return rec, decision


def check_hold_focal(hold_focal: bool, camera_model: str | None) -> None:
    """A ``UserError`` for ``--hold-focal`` without ``--camera-model auto``: only the lens
    refinement of ``auto`` frees the focal it held."""
    if hold_focal and camera_model != AUTO:
        raise UserError("--hold-focal needs --camera-model auto (the lens refinement frees the "
                        "focal it held)")


def map_and_refine(map_once: Callable[[Mapping[str, Any] | None], pycolmap.Reconstruction | None],
                   options: Mapping[str, Any] | None, stages: Any, refine_lens: bool = True,
                   out_of_time: Callable[[], bool] = lambda: False
                   ) -> pycolmap.Reconstruction | None:
    """Map (``map_once(mapper options)``, which records ``mapping_focal`` in ``stages.data``),
    then ``refine`` the lens. A mapping that held the focal at its EXIF prior and built no
    model, or whose refinement wants the focal moved beyond ``MAX_HELD_FOCAL_CHANGE``, had a
    wrong prior: map again with the focal refined, as COLMAP does (caliterra with its prior at
    0.8x: 0.94 px held, 0.75 px refined; docs/results.md "Speed"). The decision goes to
    ``stages.data["camera_model"]``; the first try's time counts in the map stage's.
    ``out_of_time()`` true after mapping (the map stage's limit reached): the model is kept as
    mapped, unrefined, so that the limit bounds the lens refinement too."""
    options = dict(options or {})
    chosen = user_focal_choice(options) is not None  # never overridden

    def again(why: str, seconds: float, **note: Any) -> pycolmap.Reconstruction | None:
        logger.warning("warning: %s: mapping again with the focal refined", why)
        rec = map_once({**options, FOCAL_OPTION: True})
        stages.add("map", seconds)
        stages.data["mapping_focal"] = {"held": False, "reason": f"{why}: mapped again with "
                                        "the focal refined", **note}
        return rec

    rec = map_once(options)
    if not refine_lens:
        return rec
    if rec is None and stages.data["mapping_focal"]["held"] and not chosen:
        rec = again("no model with the focal held at its EXIF prior", stages.timings["map"])
    if rec is None:
        return None
    if out_of_time():
        mapped = mapped_models(rec)
        stages.data["camera_model"] = {"mapped_with": mapped, "kept": mapped, "skipped": True,
                                       "reason": "not refined: the map stage's time limit was reached"}
        logger.warning("warning: lens refinement skipped: the map stage's time limit was reached")
        return rec
    with stages.timed("camera_model"):
        rec, decision = refine(rec, focal_held=stages.data["mapping_focal"]["held"])
    if "warning" in decision and not chosen:
        rec = again(f"the lens refinement moved the EXIF focal by {decision['focal_change']:+.0%}"
                    f", beyond {MAX_HELD_FOCAL_CHANGE:.0%}",
                    stages.timings["map"] + stages.timings["camera_model"], first_try=decision)
        if rec is None:
            return None
        with stages.timed("camera_model"):
            rec, decision = refine(rec)
    stages.data["camera_model"] = decision
    logger.info("[camera] %s kept: %s", decision["kept"], decision["reason"])
    return rec
