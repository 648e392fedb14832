"""The run's verdict (sfm.verdict) on a real report and on the same report broken as the hard
survey of the issue was: upside down, 42 m off its GPS, geo-registration on 6 of 27 photos."""

from __future__ import annotations

import copy
import json

import pytest

from drkf_sfm import cli
from drkf_sfm.sfm import verdict

SIGMA = 5.0


def _real(run) -> dict:
    return json.loads((run["out"] / "report.json").read_text())


@pytest.fixture
def run(caliterra_recon):
    return caliterra_recon


def test_the_real_subset_is_good_and_its_report_says_so_first(run):
    report = _real(run)
    assert next(iter(report)) == "verdict"
    v = report["verdict"]
    assert v["verdict"] == verdict.GOOD, v["reasons"]
    assert v["registered_consistent"] == report["registered"]
    names = {c["name"] for c in v["checks"]}
    assert {"registered_share", "gps_median_sigmas", "georef_inlier_share",
            "reprojection_error_px", "points_per_photo", "nadir_tilt_deg"} <= names
    html = (run["out"] / "report.html").read_text()
    assert 'data-verdict="good"' in html and html.index("Verdict") < html.index("<h2>Summary")


def _broken(report: dict) -> dict:
    r = copy.deepcopy(report)
    geo = r["georegistration"]
    for name, res in geo["per_image"].items():
        res["horizontal_m"] = 42.0 if name != sorted(geo["per_image"])[0] else 3.0
    r["gps_residuals"]["horizontal_m"]["median"] = 42.0
    geo["num_inliers"] = max(1, round(len(geo["per_image"]) * 6 / 27))
    geo["mean_view_tilt_from_nadir_deg"] = 117.0
    return r


def test_an_upside_down_model_off_its_gps_fails_with_reasons(run):
    v = verdict.decide(_broken(_real(run)), SIGMA, nadir_block=True)
    assert v["verdict"] == verdict.FAILED
    assert v["registered_consistent"] == 1
    assert len(v["inconsistent"]) == len(_real(run)["georegistration"]["per_image"]) - 1
    failed = {c["name"] for c in v["checks"] if c["status"] == verdict.FAILED}
    assert {"nadir_tilt_deg", "gps_median_sigmas", "georef_inlier_share", "registered_share"} <= failed
    assert any("straight down" in r for r in v["reasons"])


@pytest.mark.parametrize("key, value, status", [
    ("gps_median_sigmas", 4.0, verdict.SUSPECT), ("gps_median_sigmas", 7.0, verdict.FAILED),
    ("reprojection_error_px", 2.0, verdict.SUSPECT), ("focal_ratio_error", 0.6, verdict.FAILED)])
def test_each_threshold_sets_the_status(run, key, value, status):
    report = copy.deepcopy(_real(run))
    if key == "gps_median_sigmas":
        report["gps_residuals"]["horizontal_m"]["median"] = value * SIGMA
    elif key == "reprojection_error_px":
        report["mean_reprojection_error_px"] = value
    else:
        report["focal_vs_prior"] = {"1": {"prior_px": 1000.0, "mapped_px": 1600.0, "ratio": 1 + value}}
    v = verdict.decide(report, SIGMA, nadir_block=True)
    assert v["verdict"] == status
    assert [c["status"] for c in v["checks"] if c["name"] == key] == [status]


def test_no_model_is_failed():
    assert verdict.decide({"images": 5, "registered": 0}, SIGMA, True)["verdict"] == verdict.FAILED


def test_help_says_what_the_exit_codes_mean(capsys):
    with pytest.raises(SystemExit):
        cli.main(["reconstruct", "--help"])
    text = capsys.readouterr().out
    assert "exit status" in text and "3  verdict failed" in text and "--keep-going" in text


def test_failed_verdict_exits_3_unless_keep_going(run, tmp_path, monkeypatch, capsys):
    """The CLI's exit status follows the verdict; the last lines print it."""
    from drkf_sfm.sfm import cli as sfm_cli

    out = tmp_path / "copy"
    out.mkdir()
    report = _real(run)
    report["verdict"] = verdict.decide(_broken(report), SIGMA, True)
    (out / "report.json").write_text(json.dumps(report))
    assert sfm_cli._finish("map", out, "x") == 3
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[1].startswith("verdict: FAILED - 1 of")
    report["verdict"] = verdict.decide(_real(run), SIGMA, True)
    (out / "report.json").write_text(json.dumps(report))
    assert sfm_cli._finish("map", out, "x") == 0


def test_the_map_stage_stops_at_its_time_limit_and_says_so(run, tmp_path):
    import time

    out = tmp_path / "limited"
    start = time.monotonic()
    code = cli.main(["map", str(run["images"]), "--database", str(run["out"] / "database.db"),
                     "--output", str(out), "--map-time-limit", "1", "--keep-going"])
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    limit = report["map_time_limit"]  # the attempt kept: the first or a rung, each with its share
    assert limit["limit_s"] == 1.0 and limit["reached"] and limit["attempt_limit_s"] <= 1.0
    assert report["verdict"]["verdict"] in (verdict.SUSPECT, verdict.FAILED)
    assert any("time limit" in r for r in report["verdict"]["reasons"])
    assert report["timings_s"]["map"] < 15 and time.monotonic() - start < 120


def test_the_default_time_limit_is_recorded(run):
    """1600 x 1200 photos get the reference limit, 20 s + 4 s a photo for the first attempt
    and as much again for the rungs."""
    import pycolmap

    from drkf_sfm.sfm import mapping

    with pycolmap.Database.open(str(run["out"] / "database.db")) as db:
        num_images, pixels = db.num_images(), mapping.database_pixels(db)
    assert pixels == 1600 * 1200
    limit = _real(run)["map_time_limit"]
    assert limit["limit_s"] == 2 * (20.0 + 4.0 * num_images) and not limit["reached"]
    assert abs(limit["attempt_limit_s"] - (20.0 + 4.0 * num_images)) < 1.0


def test_the_default_time_limit_shrinks_with_the_photos():
    from drkf_sfm.sfm.time_limit import default_time_limit

    # the first attempt's 20 s + 4 s a photo, and as much again for the rungs
    assert default_time_limit(30, 1600 * 1200) == default_time_limit(30) == 280.0
    assert default_time_limit(30, 4000 * 3000) == 280.0  # extraction works at 1600 px at most
    assert default_time_limit(30, 640 * 480) == 112.0  # 0.4x: 8 s + 1.6 s a photo, 2x
    assert default_time_limit(30, 320 * 240) == 56.0
    assert default_time_limit(30, 0) == 280.0


def test_a_failed_check_is_the_first_reason():
    """A model with a suspect share of placed photos and a failed GPS residual: the failed
    check leads the reasons, whatever the order of the checks."""
    from drkf_sfm.sfm.verdict import CHECKS, decide

    names = [c.name for c in CHECKS]
    assert names.index("registered_share") < names.index("gps_median_sigmas")
    report = {"images": 30, "registered": 29, "points3D": 20000, "mean_reprojection_error_px": 0.5,
              "georegistration": {"registered": True, "inliers": 20, "per_image": {
                  f"p{i}.jpg": {"horizontal_m": 4.0 if i < 26 else 80.0} for i in range(29)}},
              "gps_residuals": {"horizontal_m": {"median": 40.0}}}
    v = decide(report, sigma_h=5.0, nadir_block=False)
    assert v["verdict"] == "failed"
    assert v["reasons"][0].startswith("median horizontal GPS residual") and "failed" in v["reasons"][0]
