"""The mapped focal against the EXIF one: keep the prior where the images cannot tell them apart.

Over flat ground focal length and flying height trade against each other: a block mapped a few
per cent off its true focal reprojects as well as at the truth, and the mapper's choice along
that valley is arbitrary, yet it scales the heights and bends the cameras' positions (simulated
surveys: a focal 1-5 % off its truth put the cameras 0.08-0.67 m off after the best similarity;
at the EXIF focal 0.04-0.33 m: docs/results/sfm.md, "The focal the images cannot tell").

``focal_at_prior`` adjusts the model twice from the same start, with the focal free and held at
its EXIF prior, and keeps the prior when the images are consistent with it: the rise of the
squared reprojection error, in units of the residuals' own variance, is within the 95 % quantile
of chi-square with one degree of freedom per focal held (the likelihood-ratio test of the prior's
value). Where relief or tilt fix the focal the test rejects a prior a few per cent off (caliterra:
chi-square 3,591 for a prior 4 % off), so the mapped focal stays.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pycolmap

from .camera_model import FUNCTION_TOLERANCE, adjustment_options

logger = logging.getLogger(__name__)

# A mapped focal this far from the EXIF prior is worth a warning: on flat ground focal length
# and depth trade against each other and the reprojection error cannot tell (a 2,000-photo
# simulated block once mapped at 0.26x its true focal with 0.23 px: docs/results.md "Speed").
# The shared surveys map within 2-4 % of their priors.
MAX_PRIOR_DEVIATION = 0.25
# A focal within this of its prior is at it: nothing to try.
PRIOR_TRIAL_MIN = 0.001
# The test's level: 95 % quantiles of chi-square with k degrees of freedom (k focals held).
CHI2_95 = (3.841, 5.991, 7.815, 9.488, 11.070, 12.592, 14.067, 15.507)
# The residuals' standard deviation is never taken below this (px): an exact synthetic model has
# none, and no detector locates its keypoints better.
SIGMA_FLOOR_PX = 0.1
# A rise this many times the limit against the model as mapped is a rejection without the free
# adjustment (the simulated surveys' rises against the mapped model were within -6 to 5)
QUICK_REJECT = 10.0
# Beyond a lens's manufacturing tolerance a mapped focal is implausible, and the prior is also kept
# when it costs at most PRIOR_MAX_COST of mean reprojection error (a wide-lens survey once mapped
# at 1.23x its true focal with the same error to 1e-4 px, its cameras 1.06 m off; at the prior:
# 0.15 m). A wrong prior costs error (caliterra with its prior at 0.8x: 0.94 against 0.75 px).
PRIOR_TRIAL_DEVIATION = 0.10
PRIOR_MAX_COST = 0.01
PRIOR_MAX_COST_PX = 0.001  # and this much in any case (an exact model has no error to scale)


def focal_against_prior(rec: pycolmap.Reconstruction, database_path: str | Path
                        ) -> tuple[dict[str, dict[str, float]], list[str]]:
    """Each camera's focal in ``rec`` against its EXIF prior in the database (cameras with
    no EXIF focal are left out): ({camera id: prior, mapped, ratio}, warning lines)."""
    with pycolmap.Database.open(str(database_path)) as db:
        priors = {c.camera_id: c for c in db.read_all_cameras() if c.has_prior_focal_length}
    table, warnings = {}, []
    for cid, cam in rec.cameras.items():
        if cid not in priors:
            continue
        f0, f = priors[cid].mean_focal_length(), cam.mean_focal_length()
        table[str(cid)] = {"prior_px": round(f0, 1), "mapped_px": round(f, 1),
                           "ratio": round(f / f0, 3)}
        if abs(f / f0 - 1) > MAX_PRIOR_DEVIATION:
            warnings.append(
                f"camera {cid}: the model's focal length is {f:.0f} px, {f / f0:.2f}x its EXIF "
                f"prior of {f0:.0f} px. Over flat ground focal length and depth can trade "
                f"against each other, so the model's heights may be scaled. If the EXIF focal is "
                f"right, map again with it fixed: --mapper-option ba_refine_focal_length=false")
    return table, warnings


def prior_focals(database_path: str | Path) -> dict[int, float]:
    """Camera id -> EXIF focal prior (px) of the database's cameras that have one."""
    with pycolmap.Database.open(str(database_path)) as db:
        return {c.camera_id: c.mean_focal_length() for c in db.read_all_cameras()
                if c.has_prior_focal_length}


def _with_focal(cam: pycolmap.Camera, focal: float) -> pycolmap.Camera:
    scale = focal / cam.mean_focal_length()
    params = list(cam.params)
    for i in cam.focal_length_idxs():
        params[i] *= scale
    cam.params = params
    return cam


def mean_error(rec: pycolmap.Reconstruction) -> float:
    """Mean reprojection error (px) of ``rec``, its points' errors brought up to date."""
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error())


def squared_residuals(rec: pycolmap.Reconstruction) -> tuple[float, int]:
    """(sum of squared reprojection residuals in px^2, number of residuals: two per observation)."""
    total, n = 0.0, 0
    for image in rec.images.values():
        if not image.has_pose:
            continue
        seen = [p for p in image.points2D if p.has_point3D()]
        if not seen:
            continue
        xy = np.array([p.xy for p in seen])
        xyz = np.array([rec.points3D[p.point3D_id].xyz for p in seen])
        uv = np.asarray(rec.cameras[image.camera_id].img_from_cam(image.cam_from_world() * xyz))
        r = uv - xy
        total, n = total + float((r * r).sum()), n + r.size
    return total, n


def chi2_95(k: int) -> float:
    """The 95 % quantile of chi-square with ``k`` degrees of freedom (Wilson-Hilferty past 8)."""
    if k <= len(CHI2_95):
        return CHI2_95[k - 1]
    a = 2.0 / (9.0 * k)
    return k * (1.0 - a + 1.6449 * math.sqrt(a)) ** 3


def _adjusted(rec: pycolmap.Reconstruction, focals: Mapping[int, float] | None) -> pycolmap.Reconstruction:
    """A copy of ``rec`` bundle-adjusted, its principal points fixed; with ``focals`` those
    cameras' focals are set to them and held."""
    out = pycolmap.Reconstruction(rec)
    opts = adjustment_options(FUNCTION_TOLERANCE)
    opts.refine_principal_point = False
    if focals:
        for cid, focal in focals.items():
            out.cameras[cid] = _with_focal(out.cameras[cid], focal)
        opts.refine_focal_length = False
    pycolmap.bundle_adjustment(out, opts)
    return out


def focal_at_prior(rec: pycolmap.Reconstruction, priors: Mapping[int, float]
                   ) -> tuple[pycolmap.Reconstruction, dict[str, Any] | None]:
    """``rec``, or a copy with the focals that are off their EXIF ``priors`` held at them, when
    the images are consistent with the priors (the module's test), or, for a focal more than
    PRIOR_TRIAL_DEVIATION off, when that costs at most PRIOR_MAX_COST of reprojection error;
    and the decision (None: every focal is at its prior)."""
    deviation = {cid: abs(cam.mean_focal_length() / priors[cid] - 1)
                 for cid, cam in rec.cameras.items() if cid in priors}
    off = {cid: priors[cid] for cid, d in deviation.items() if d > PRIOR_TRIAL_MIN}
    if not off or rec.num_reg_images() < 2:
        return rec, None
    held, limit = _adjusted(rec, off), chi2_95(len(off))
    (sse_free, n), (sse_held, _) = squared_residuals(rec), squared_residuals(held)
    dof = max(n - 3 * rec.num_points3D() - 6 * rec.num_reg_images(), 1)

    def rise(sse_free: float) -> float:  # in units of the residuals' variance
        return (sse_held - sse_free) / max(sse_free / dof, SIGMA_FLOOR_PX ** 2)

    free = rec
    # Against the model as mapped (already adjusted) the rise is known to a few units; only a
    # rise near the limit needs the free adjustment from the same start (half the time saved
    # where relief fixes the focal: real surveys rise by thousands)
    if rise(sse_free) <= QUICK_REJECT * limit:
        free = _adjusted(rec, None)
        sse_free, _ = squared_residuals(free)
    chi2 = rise(sse_free)
    before, after = mean_error(free), mean_error(held)
    far = any(deviation[cid] > PRIOR_TRIAL_DEVIATION for cid in off)
    finite = math.isfinite(chi2) and math.isfinite(before) and math.isfinite(after)
    consistent = finite and chi2 <= limit
    cheap = finite and far and after <= (1 + PRIOR_MAX_COST) * before + PRIOR_MAX_COST_PX
    kept = consistent or cheap
    if not finite:  # an adjustment of a broken model diverged: nothing to compare
        why = "an adjustment diverged, so the mapped focal is kept"
    elif consistent:
        why = f"within the {limit:.2f} of chi-square at 95 %: the images do not tell the focal, so the prior's is kept"
    elif cheap:
        why = (f"beyond {limit:.2f}, but the mapped focal is more than {PRIOR_TRIAL_DEVIATION:.0%} off its "
               f"prior and the prior costs at most {PRIOR_MAX_COST:.0%} of error, so the prior's is kept")
    else:
        why = f"beyond the {limit:.2f} of chi-square at 95 %: the images tell the focal, so the mapped one is kept"
    decision = {"cameras": {str(cid): {"mapped_px": round(rec.cameras[cid].mean_focal_length(), 1),
                                       "prior_px": round(focal, 1)} for cid, focal in off.items()},
                "error_mapped_px": round(before, 4) if finite else None,
                "error_at_prior_px": round(after, 4) if finite else None,
                "chi2": round(chi2, 2) if finite else None, "chi2_limit": limit, "kept": "prior" if kept else "mapped",
                "reason": (f"at the EXIF focal the squared reprojection error rises by {chi2:.1f} "
                           f"times its variance ({after:.4f} px against {before:.4f}), {why}"
                           if finite else f"at the EXIF focal {why}")}
    logger.info("[camera] focal at its EXIF prior: %s", decision["reason"])
    return (held if kept else rec), decision
