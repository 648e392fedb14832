"""The run's verdict: ``good``, ``suspect`` or ``failed``, from measurable checks of the model.

A mapper that returns a model has not necessarily found the survey: repetitive fields and
rolling-shutter photos can give a model with a low reprojection error that is upside down or
tens of metres off its GPS. Each check compares one figure of ``report.json`` with two
thresholds (``CHECKS``, documented in docs/robustness.md); the verdict is the worst status.
"Registered" counts only photos placed consistently with their GPS (within
``GPS_CONSISTENT_SIGMAS`` x the prior's horizontal sigma, at least ``GPS_CONSISTENT_MIN_M``, and,
when the model as a whole agrees with the GPS (median residual within 3 sigma), at least
``GPS_CONSISTENT_MEDIANS`` x the median residual: a survey whose GPS is weak everywhere, like
caliterra's, is judged by its own spread); the others are listed with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

GOOD, SUSPECT, FAILED = "good", "suspect", "failed"
RANK = {GOOD: 0, SUSPECT: 1, FAILED: 2}  # smaller is better

GPS_CONSISTENT_SIGMAS = 6.0    # a photo this far from its GPS (x sigma_h) is not placed by it
GPS_CONSISTENT_MIN_M = 20.0    # ... and never closer than this (consumer GPS, weak altitude)
GPS_CONSISTENT_MEDIANS = 3.0   # ... nor than this many median residuals, in an agreeing model
MODEL_AGREES_SIGMAS = 3.0      # the median residual (x sigma_h) of a model that agrees with GPS


@dataclass(frozen=True)
class Check:
    """``name``: what is measured; ``suspect``/``failed``: thresholds on it; ``above``: the
    figure is bad when above them (else when below)."""

    name: str
    what: str
    suspect: float
    failed: float
    above: bool = True

    def status(self, value: float) -> str:
        bad = (lambda t: value > t) if self.above else (lambda t: value < t)
        return FAILED if bad(self.failed) else SUSPECT if bad(self.suspect) else GOOD


CHECKS: tuple[Check, ...] = (
    Check("registered_share", "photos placed consistently with their GPS / photos", 0.9, 0.5, above=False),
    Check("gps_median_sigmas", "median horizontal GPS residual / the prior's horizontal sigma", 3.0, 6.0),
    Check("georef_inlier_share", "photos geo-registration kept as inliers / registered photos with GPS",
          0.5, 0.3, above=False),
    Check("focal_ratio_error", "largest |mapped focal / EXIF focal - 1| over the cameras", 0.25, 0.5),
    Check("nadir_tilt_deg", "mean viewing direction against straight down (a block of photos that "
          "share one viewing direction only)", 30.0, 60.0),
    Check("reprojection_error_px", "mean reprojection error", 1.5, 4.0),
    Check("points_per_photo", "3D points per registered photo", 100.0, 20.0, above=False),
)


def consistent_photos(report: Mapping[str, Any], sigma_h: float) -> tuple[list[str], dict[str, str]]:
    """(photos placed consistently with their GPS, {photo: reason} for the registered others)."""
    limit = max(GPS_CONSISTENT_SIGMAS * sigma_h, GPS_CONSISTENT_MIN_M)
    per_image = ((report.get("georegistration") or {}).get("per_image")) or {}
    median = ((report.get("gps_residuals") or {}).get("horizontal_m") or {}).get("median")
    if median is not None and median <= MODEL_AGREES_SIGMAS * sigma_h:
        limit = max(limit, GPS_CONSISTENT_MEDIANS * median)
    ok, off = [], {}
    for name, r in sorted(per_image.items()):
        if r["horizontal_m"] <= limit:
            ok.append(name)
        else:
            off[name] = f"placed {r['horizontal_m']:.0f} m from its GPS (limit {limit:.0f} m)"
    return ok, off


def placed_photos(report: Mapping[str, Any], sigma_h: float) -> int:
    """Registered photos placed consistently with their GPS; photos without GPS cannot
    contradict it and count as placed (all registered ones without geo-registration)."""
    registered = int(report.get("registered") or 0)
    geo = report.get("georegistration") or {}
    if not geo.get("registered"):
        return registered
    ok, _ = consistent_photos(report, sigma_h)
    return len(ok) + max(0, registered - len(geo.get("per_image") or {}))


def figures(report: Mapping[str, Any], sigma_h: float, nadir_block: bool) -> dict[str, float]:
    """The checked figures of a report (a figure that cannot be measured is left out)."""
    out: dict[str, float] = {}
    n = int(report.get("images") or 0)
    registered = int(report.get("registered") or 0)
    geo = report.get("georegistration") or {}
    with_gps = geo.get("per_image") or {}
    if n:
        out["registered_share"] = placed_photos(report, sigma_h) / n
    residuals = report.get("gps_residuals") or {}
    if residuals.get("horizontal_m") and sigma_h > 0:
        out["gps_median_sigmas"] = residuals["horizontal_m"]["median"] / sigma_h
    if geo.get("registered") and with_gps:
        out["georef_inlier_share"] = geo.get("num_inliers", 0) / len(with_gps)
    ratios = [abs(v["ratio"] - 1) for v in (report.get("focal_vs_prior") or {}).values()
              if v.get("ratio") is not None]
    if ratios:
        out["focal_ratio_error"] = max(ratios)
    tilt = geo.get("mean_view_tilt_from_nadir_deg")
    if nadir_block and tilt is not None:
        out["nadir_tilt_deg"] = tilt
    if report.get("mean_reprojection_error_px") is not None and registered:
        out["reprojection_error_px"] = report["mean_reprojection_error_px"]
    if registered:
        out["points_per_photo"] = report.get("points3D", 0) / registered
    return out


def decide(report: Mapping[str, Any], sigma_h: float, nadir_block: bool) -> dict[str, Any]:
    """``{"verdict", "reasons", "checks", "registered_consistent", "inconsistent"}`` of a report."""
    if not report.get("registered"):
        return {"verdict": FAILED, "reasons": ["no model was built"], "checks": [],
                "registered_consistent": 0, "inconsistent": {}}
    values = figures(report, sigma_h, nadir_block)
    checks, reasons, worst = [], [], GOOD
    for c in CHECKS:
        if c.name not in values:
            continue
        status = c.status(values[c.name])
        checks.append({"name": c.name, "what": c.what, "value": round(float(values[c.name]), 3),
                       "suspect_if": f"{'>' if c.above else '<'} {c.suspect:g}",
                       "failed_if": f"{'>' if c.above else '<'} {c.failed:g}", "status": status})
        if status != GOOD:
            reasons.append((RANK[status], f"{c.what}: {values[c.name]:.3g} ({status}: "
                           f"{'above' if c.above else 'below'} {c.failed if status == FAILED else c.suspect:g})"))
        worst = max(worst, status, key=RANK.__getitem__)
    limit = report.get("map_time_limit") or {}
    if limit.get("reached"):
        seconds = limit.get("attempt_limit_s") or limit["limit_s"]
        reasons.append((RANK[SUSPECT], f"mapping stopped at its time limit ({seconds:.0f} s): "
                        "the model is what was built by then (a busy or slow machine reaches it sooner: "
                        "run again with --map-time-limit SECONDS, or 0 for none)"))
        worst = max(worst, SUSPECT, key=RANK.__getitem__)
    # the checks that failed come first: the report's first line is why the verdict is what it is
    reasons = [r for _, r in sorted(reasons, key=lambda r: -r[0])]
    _, off = consistent_photos(report, sigma_h)
    return {"verdict": worst, "reasons": reasons, "checks": checks,
            "registered_consistent": placed_photos(report, sigma_h), "inconsistent": off}


def summary_line(v: Mapping[str, Any], images: int) -> str:
    """The CLI's closing line: verdict, photos placed, and the first reason."""
    head = f"verdict: {v['verdict'].upper()} - {v['registered_consistent']} of {images} photos placed consistently with their GPS"
    return head + (f"; {v['reasons'][0]}" if v["reasons"] else "")
