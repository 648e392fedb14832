"""The focal length while mapping: held at its EXIF prior, bounded around it, and why.

With --hold-focal (GPS priors and an EXIF focal on every camera), the focal length stays at its
prior while mapping, and is freed only by the final lens refinement (``camera_model.refine``).
Over flat ground focal length and depth trade against each other: the adjustments with priors
spent most of their time creeping along that direction, and stopping them earlier (1e-5) let
a 2,000-photo simulated block slide to 0.26x its focal; with the focal held, 1e-5 is safe and
caliterra maps in half the time (docs/results.md, "Speed"). Not the default: with the focal
held, the radial term and the curvature of a flat block trade instead (that block came out
domed, 2.5 m median from the truth; 0.27 m with the focal refined), and holding the radial
term too misplaced photos of a real, distorting lens by 18 m (lewis; docs/results.md, "The
focal and the dome").

Refined, a trusted EXIF focal still bounds it (``FOCAL_BOUND``): a GPS-tagged block that maps
at several times (or a fraction of) its EXIF focal has found a wrong model, not the lens.
COLMAP's own bound (``min/max_focal_length_ratio``) drops the photos of a camera that leaves
it, but only once a model holds 20 photos; a smaller fragment can run away (a held-out park
survey: 13 photos at 7.5x), so a pass whose model left the bound is mapped again with the
focal held (``mapping.run_mapping``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import pycolmap

FOCAL_OPTION = "ba_refine_focal_length"
FIXED_FOCAL = {FOCAL_OPTION: False, "ba_global_function_tolerance": 1e-5}
# Zoom, crop and a wrong sensor width move a trusted EXIF focal by percent; a runaway model
# by several times. The bound is the verdict's own line for a failed focal (``verdict``,
# focal_ratio_error 0.5): a pass the verdict would fail for its focal is mapped again held.
FOCAL_BOUND = (0.5, 1.5)


def user_focal_choice(options: Mapping[str, Any] | None) -> tuple[str, Any] | None:
    """(name, value) of the user's own ``ba_refine_focal_length`` among mapper ``options``
    (also ``incremental_options.*`` of the hierarchical mapper), None if they set none."""
    return next(((k, v) for k, v in (options or {}).items()
                 if k.split(".")[-1] == FOCAL_OPTION), None)


def holds_focal(database_path: str | Path, use_priors: bool) -> bool:
    """Whether mapping can keep the focal at its EXIF prior (``FIXED_FOCAL``): with priors and
    an EXIF focal on every camera (else COLMAP's guess, 1.2x the long side, must be refined)."""
    if not use_priors:
        return False
    with pycolmap.Database.open(str(database_path)) as db:
        cameras = db.read_all_cameras()
    return bool(cameras) and all(c.has_prior_focal_length for c in cameras)


def _exif_focals(database_path: str | Path) -> dict[int, pycolmap.Camera]:
    with pycolmap.Database.open(str(database_path)) as db:
        return {c.camera_id: c for c in db.read_all_cameras()}


def focal_bound(database_path: str | Path, use_priors: bool) -> dict[str, float]:
    """COLMAP's focal sanity bounds (``min/max_focal_length_ratio``, shares of the image's long
    side) at ``FOCAL_BOUND`` (low, high) x the EXIF focal, as mapper options, where the
    focal is trusted (``holds_focal``); empty where it is not."""
    if not holds_focal(database_path, use_priors):
        return {}
    ratios = [c.mean_focal_length() / max(c.width, c.height)
              for c in _exif_focals(database_path).values()]
    lo, hi = min(ratios) * FOCAL_BOUND[0], max(ratios) * FOCAL_BOUND[1]
    return {"min_focal_length_ratio": lo, "max_focal_length_ratio": hi,
            "mapper.min_focal_length_ratio": lo, "mapper.max_focal_length_ratio": hi}


def outside_bound(rec: pycolmap.Reconstruction, database_path: str | Path) -> float | None:
    """The model's focal over its EXIF prior for the camera furthest outside the bound
    (``FOCAL_BOUND``), or None where every camera stays within it."""
    exif = _exif_focals(database_path)
    worst = None
    for cid, cam in rec.cameras.items():
        if cid not in exif or not exif[cid].has_prior_focal_length:
            continue
        r = cam.mean_focal_length() / exif[cid].mean_focal_length()
        if not FOCAL_BOUND[0] <= r <= FOCAL_BOUND[1] and (worst is None or
                                                         abs(r - 1) > abs(worst - 1)):
            worst = r
    return worst


def focal_note(fixed: bool, use_priors: bool, mapper: str, options: Mapping[str, Any],
               hold: bool) -> dict[str, Any]:
    """report.json's ``mapping_focal``: whether the focal stayed at its EXIF prior, and why."""
    choice = user_focal_choice(options)
    if choice is not None:
        key, value = choice
        return {"held": not value, "reason": f"mapper option {key}={value}"}
    if fixed and mapper == "gps-seeded" and not hold:
        why = ("the gps-seeded mapper holds the EXIF focal its GPS seed was built with; "
               "the lens refinement of --camera-model auto frees it")
    elif fixed:
        why = "GPS priors and an EXIF focal on every camera; the lens refinement frees it"
    elif mapper == "global":
        why = "the global mapper takes no GPS priors"
    elif not hold:
        why = ("refined while mapping (COLMAP's default; --hold-focal with --camera-model auto "
               "holds it)")
    else:
        why = "no GPS priors" if not use_priors else "a camera has no EXIF focal"
    return {"held": fixed, "reason": why}
