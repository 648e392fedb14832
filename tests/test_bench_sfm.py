"""pipelines/bench_sfm.py: residual pattern, summary table, and the peer on 4 caliterra images."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from drkf_sfm.sfm import exif, georef

from conftest import CALITERRA, load_pipeline  # noqa: E402  (../shared beside the repository)
# two neighbouring strips flown in opposite directions, 2 images each (not collinear)
SUBSET = ["IMG_9390.jpg", "IMG_9391.jpg", "IMG_9396.jpg", "IMG_9397.jpg"]


bench = load_pipeline("bench_sfm")


def _lawnmower(lag: float = 3.0) -> tuple[dict, dict]:
    """4 strips of 8 images flown north/south alternately; camera centres lag `lag` m
    behind the GPS along the heading, plus a 0.5 m/image altitude drift of the GPS."""
    gps, res = {}, {}
    k = 0
    for s in range(4):
        ys = np.arange(8) * 10.0
        heading = 1.0 if s % 2 == 0 else -1.0
        for y in (ys if heading > 0 else ys[::-1]):
            name = f"IMG_{k:04d}.jpg"
            gps[name] = np.array([s * 30.0, y, 100.0 + 0.5 * k])
            res[name] = np.array([0.0, -lag * heading, -0.5 * k])
            k += 1
    return gps, res


def test_residual_pattern_separates_strip_directions():
    gps, res = _lawnmower(lag=3.0)
    p = bench.residual_pattern(res, gps)
    assert p["num_strips"] == 4
    assert abs(abs(p["main_axis_enu"][1]) - 1.0) < 1e-6   # flight lines run north-south
    # the lag is opposite in world coordinates for the two directions
    fwd, bwd = p["forward"]["along_median_m"], p["backward"]["along_median_m"]
    assert fwd == pytest.approx(-bwd) and abs(fwd) == pytest.approx(3.0)
    assert p["forward"]["across_median_m"] == pytest.approx(0.0, abs=1e-9)
    assert p["vertical_slope_m_per_image"] == pytest.approx(-0.5)
    assert p["forward"]["images"] + p["backward"]["images"] + p["off_axis_images"] == len(gps)


def _row(**kw):
    row = {"name": "ours", "label": "ours (x)", "folder": "/x", "complete": True, "error": None,
           "images": 10, "registered": 9, "points3D": 1234, "mean_track_length": 3.456,
           "mean_reprojection_error_px": 0.6123, "georegistered": True, "georef_inliers": 9,
           "georef_vertical": "levelled", "gps_h_median_m": 7.46, "gps_h_max_m": 13.1,
           "gps_v_median_m": 9.04, "timings_s": {"extract": 7.2, "map": "skipped (done)"},
           "wall_s": 18.4, "unregistered_images": ["IMG_9.jpg"], "origin": {"lat": 1},
           "pairs": {"matched": 45, "verified": 40}}
    row.update(kw)
    return row


def test_markdown_table_rows_and_failures():
    summary = {"images_dir": "/imgs", "num_images": 10, "command": "bench_sfm x",
               "pipelines": [_row(), _row(name="colmap-spatial", label="peer", complete=False,
                                          error="RuntimeError: no model", registered=0,
                                          points3D=0, mean_track_length=None,
                                          mean_reprojection_error_px=None,
                                          gps_h_median_m=None, gps_h_max_m=None,
                                          gps_v_median_m=None, georegistered=False,
                                          unregistered_images=[], origin=None, pairs={})],
               "agreement": {}}
    md = bench.markdown(summary)
    lines = md.splitlines()
    row = next(s for s in lines if s.startswith("| ours (x) |"))
    assert "| 9/10 | 40 / 45 | 1234 | 3.46 | 0.612 | 7.5 / 13.1 | 9.0 |" in row
    assert "extract 7, map (skipped (done))" in row and row.endswith("| 18 |")
    peer = next(s for s in lines if s.startswith("| peer **FAILED** |"))
    assert "| 0/10 | - | 0 | - | - | - / - | - |" in peer
    assert "- peer: RuntimeError: no model" in md
    assert "- ours (x): 1 unregistered: IMG_9.jpg" in md


@pytest.mark.skipif(not CALITERRA.is_dir(), reason="caliterra dataset not present")
def test_peer_on_four_images_is_registered_in_our_frame_and_resumes(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for n in SUBSET:
        (images / n).symlink_to(CALITERRA / n)
    out = tmp_path / "out"
    argv = [str(images), "--output", str(out), "--skip-ours", "--peer-matching", "exhaustive",
            "--peer-max-features", "1024"]
    assert bench.main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    (row,) = s["pipelines"]
    assert row["name"] == "colmap-exhaustive" and row["registered"] == 4
    assert row["georegistered"] and row["gps_h_median_m"] < 20
    gps = {n: exif.read_gps(images / n) for n in SUBSET}
    o = georef.enu_origin(gps)
    assert [row["origin"][k] for k in ("lat", "lon", "alt")] == pytest.approx(list(o))
    assert (out / "colmap-exhaustive" / "overview.png").is_file()
    assert "| pycolmap SIFT, exhaustive matching (no priors) | 4/4 | 6 / 6 |" in (
        out / "summary.md").read_text()
    # a re-run reuses the finished peer (no new extraction or mapping)
    t0 = time.perf_counter()
    assert bench.main(argv) == 0
    assert time.perf_counter() - t0 < 5
    again = json.loads((out / "summary.json").read_text())["pipelines"][0]
    assert again["timings_s"] == row["timings_s"] and again["points3D"] == row["points3D"]
