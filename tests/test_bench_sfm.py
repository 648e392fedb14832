"""The SfM benchmark (bench.sfm_compare, pipelines/bench_sfm.py): residual pattern, summary
table, the script, and the peer on 4 caliterra images."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drkf_sfm.bench import sfm_compare
from drkf_sfm.bench.tables import sfm_summary_markdown
from drkf_sfm.sfm import exif, georef

from conftest import CALITERRA  # noqa: E402  (../shared beside the repository)
# two neighbouring strips flown in opposite directions, 2 images each (not collinear)
SUBSET = ["IMG_9390.jpg", "IMG_9391.jpg", "IMG_9396.jpg", "IMG_9397.jpg"]
SCRIPT = Path(__file__).resolve().parents[1] / "pipelines" / "bench_sfm.py"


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
    p = sfm_compare.residual_pattern(res, gps)
    assert p["num_strips"] == 4
    assert abs(abs(p["main_axis_enu"][1]) - 1.0) < 1e-6   # flight lines run north-south
    # the lag is opposite in world coordinates for the two directions
    fwd, bwd = p["forward"]["along_median_m"], p["backward"]["along_median_m"]
    assert fwd == pytest.approx(-bwd) and abs(fwd) == pytest.approx(3.0)
    assert p["forward"]["across_median_m"] == pytest.approx(0.0, abs=1e-9)
    assert p["vertical_slope_m_per_image"] == pytest.approx(-0.5)
    assert p["forward"]["images"] + p["backward"]["images"] + p["off_axis_images"] == len(gps)


def test_flight_axis_and_strip_directions():
    gps, _ = _lawnmower()
    axis = sfm_compare.flight_axis(gps)
    assert abs(axis[1]) == pytest.approx(1.0) and abs(axis[0]) < 1e-9
    strips = sfm_compare.strip_directions(gps, axis)
    # inside the strips; the first image of a strip looks across the turn (direction 0)
    first = [strips[f"IMG_{k:04d}.jpg"] for k in range(1, 7)]
    second = [strips[f"IMG_{k:04d}.jpg"] for k in range(9, 15)]
    assert strips["IMG_0008.jpg"][1] == 0
    assert {s for s, _ in first} == {0} and {s for s, _ in second} == {1}
    assert {d for _, d in first} == {1} and {d for _, d in second} == {-1}
    assert sfm_compare.residual_pattern({}, gps) == {}  # fewer than 3 residuals


def test_residual_vectors_of_registered_images_with_gps():
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_PINHOLE", width=100,
                                                    height=100, params=[100, 50, 50], camera_id=1))
    for i, name in enumerate(("a.jpg", "b.jpg"), start=1):
        im = pycolmap.Image(name=name, camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)),
                                                              [-float(i), 0.0, 0.0]))
    res = sfm_compare.residual_vectors(rec, {"a.jpg": np.array([0.5, 0.0, 0.0])})
    assert list(res) == ["a.jpg"]
    np.testing.assert_allclose(res["a.jpg"], [0.5, 0.0, 0.0])


def test_script_reports_a_missing_image_folder(tmp_path):
    r = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "none"), "--output",
                        str(tmp_path / "out"), "--peer-matching", "none"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.startswith("bench_sfm: error: the image folder")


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
    md = sfm_summary_markdown(summary)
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
    options = sfm_compare.BenchOptions(skip_ours=True, peer_matching="exhaustive",
                                       peer_max_features=1024)
    summary = sfm_compare.run(images, out, options, "test")
    assert summary["command"] == "test"
    s = json.loads((out / "summary.json").read_text())
    assert s == json.loads(json.dumps(summary))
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
    again = sfm_compare.run(images, out, options)["pipelines"][0]
    assert time.perf_counter() - t0 < 5
    assert again["timings_s"] == row["timings_s"] and again["points3D"] == row["points3D"]
