"""What breaks real surveys, simulated with ground truth: rolling shutter, a wide distorted
lens, crop rows, snow, GPS altitude drift and GPS glitches."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drkf_sfm.errors import UserError
from drkf_sfm.sfm import georef
from drkf_sfm.sim import Scene, SimConf, simulate
from drkf_sfm.sim.ground import TILE, crop_row_tiles

SMALL = dict(width=192, height=144, texture="procedural")


def test_rolling_shutter_moves_each_row_with_the_camera():
    """Row r sees the ground the camera saw at t_r: shifted by v t_r along the strip, the
    middle row unmoved (the pose in truth.json is the mid-readout one)."""
    still = Scene(SimConf(photos=6, seed=2, **SMALL))
    moving = Scene(SimConf(photos=6, seed=2, rolling_shutter=0.05, speed=12.0, **SMALL))
    i = 1
    x0, y0, _ = still.ground_points(i)
    x1, y1, _ = moving.ground_points(i)
    v = moving.velocities[i]
    assert np.linalg.norm(v) == pytest.approx(12.0)
    h = x0.shape[0]
    for r in (0, h // 2, h - 1):
        t = ((r + 0.5) / h - 0.5) * 0.05
        np.testing.assert_allclose(x1[r] - x0[r], v[0] * t, atol=1e-6)
        np.testing.assert_allclose(y1[r] - y0[r], v[1] * t, atol=1e-6)
    # strips alternate direction: the next strip flies the other way
    other = np.flatnonzero(moving.plan.strip != moving.plan.strip[i])[0]
    assert np.dot(moving.velocities[other], v) < 0


def test_gps_glitches_and_altitude_drift_are_in_the_exif_and_the_truth(tmp_path):
    conf = SimConf(photos=10, seed=1, wrong_gps=2, gps_altitude_drift=15.0, gps_noise=(0.0, 0.0), **SMALL)
    simulate(conf, tmp_path, progress=False)
    truth = json.loads((tmp_path / "truth.json").read_text())
    wrong = [im["name"] for im in truth["images"] if im["wrong_gps"]]
    assert len(wrong) == 2 and truth["images"][0]["wrong_gps"] is False
    origin = truth["origin"]
    for k, im in enumerate(truth["images"]):
        gps = georef.to_enu({"x": tuple(im["gps"])}, tuple(origin))["x"]
        off = np.asarray(im["centre_enu"]) - gps
        if im["wrong_gps"]:
            assert 80 - 1e-6 <= np.hypot(off[0], off[1]) <= 150 + 1e-6
        else:
            assert np.hypot(off[0], off[1]) < 1e-3
        assert -off[2] == pytest.approx(15.0 * k / 9, abs=1e-3)


def test_crop_rows_repeat_at_their_period():
    tiles = crop_row_tiles(np.random.default_rng(0), 4, period_px=16)
    profile = tiles[0][:, TILE // 2].mean(1)
    profile -= profile.mean()
    corr = [np.dot(profile[:-lag], profile[lag:]) / (len(profile) - lag) for lag in range(4, 40)]
    assert 4 + int(np.argmax(corr)) in (15, 16, 17)


def test_snow_has_less_contrast_than_the_cameras_noise():
    """A snow photo varies less between neighbouring pixels than the rendered sensor noise
    (std 2 grey levels) makes it, so nothing on the ground repeats from photo to photo."""
    snow = Scene(SimConf(photos=4, seed=1, **{**SMALL, "texture": "snow"}))
    field = Scene(SimConf(photos=4, seed=1, **SMALL))
    assert snow.texture_source == ["snow"]

    def detail(img: np.ndarray) -> float:  # std of the difference of horizontal neighbours
        g = img.astype(np.float32).mean(2)
        return float(np.std(g[:, 1:] - g[:, :-1]))

    noise_only = 2.0 * np.sqrt(2.0)  # the difference of two pixels' noise (std 2, all channels alike)
    assert detail(snow.render(0)) < 1.1 * noise_only
    assert detail(field.render(0)) > 2 * detail(snow.render(0))


def test_a_park_is_weak_grass_with_parking_stalls_that_repeat():
    """Park tiles: grass with less detail than the procedural ground, and parking lots whose
    stall lines repeat every 16 texels (one pattern, stall after stall)."""
    from drkf_sfm.sim.ground import park_tiles, procedural_tiles

    tiles = park_tiles(np.random.default_rng(0), 40)
    assert all(t.shape == (TILE, TILE, 3) and t.dtype == np.uint8 for t in tiles)
    grey = [t.astype(np.float32).mean(2) for t in tiles]
    # a lot: a row of near-white lines; its profile along the row repeats at 16 texels
    lots = [g for g in grey if (g > 180).sum() > 200]
    assert lots, "no parking lot in 40 tiles"
    row = max(range(TILE), key=lambda y: (lots[0][y] > 180).sum())
    profile = lots[0][row] - lots[0][row].mean()
    corr = {k: float(profile[:-k] @ profile[k:]) for k in range(8, 40)}  # past a line's width
    assert max(corr, key=corr.get) == 16
    # the grass (tiles without a lot or trees) has less fine detail than the procedural ground
    def detail(g):
        return float(np.std(g[:, 1:] - g[:, :-1]))

    grass = [detail(g) for t, g in zip(tiles, grey) if (g > 180).sum() == 0 and t[..., 2].max() < 150]
    field = [detail(t.astype(np.float32).mean(2)) for t in procedural_tiles(np.random.default_rng(0), 10)]
    assert grass and np.median(grass) < 0.5 * np.median(field)
    scene = Scene(SimConf(photos=2, seed=1, **{**SMALL, "texture": "park"}))
    assert scene.texture_source == ["park"] and scene.render(0).shape == (144, 192, 3)


def test_a_lens_that_folds_back_is_refused():
    with pytest.raises(UserError, match="folds"):
        SimConf(photos=4, camera="opencv", k1=-0.25, hfov=90).check()
    SimConf(photos=4, camera="opencv", k1=-0.08, hfov=84).check()
    with pytest.raises(UserError):
        SimConf(photos=4, k1=-0.1).check()  # k1 needs the OPENCV lens


def test_a_snow_survey_fails_fast_with_its_reason(tmp_path, capsys):
    """Featureless ground: the learned keypoints match noise, RANSAC alone verifies chance
    geometries, and the mapper used to try them until its time limit. The pairs are told from
    chance instead, so the run ends `failed` (no model: exit status 1; a failed one: 3) with each photo's
    reason, at once."""
    from drkf_sfm import cli

    survey = tmp_path / "snow"
    simulate(SimConf(photos=8, seed=4, texture="snow"), survey, progress=False)
    out = tmp_path / "out"
    code = cli.main(["reconstruct", str(survey / "images"), "--output", str(out), "--no-ortho"])
    tail = capsys.readouterr().out.strip().splitlines()
    report = json.loads((out / "report.json").read_text())
    # the gps-seeded rung may place the few photos of the pairs that beat chance, with too few
    # points to be more than a failed model (exit status 3); else there is none (1)
    registered = report["registered"]
    assert report["verdict"]["verdict"] == "failed" and code == (3 if registered else 1)
    assert "FAILED" in "\n".join(tail[-3:]) and registered < 8
    assert report["timings_s"]["map"] < 10
    assert len(report["left_out"]) == 8 - registered
