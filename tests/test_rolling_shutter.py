"""Rolling-shutter correction: capture times from EXIF, velocities along the flight, and
observations moved back to where a global-shutter camera would have seen them."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from drkf_sfm.sfm import rolling_shutter as rs
from drkf_sfm.sim import exif_writer
from conftest import add_tracks  # noqa: E402

W, H, F = 640, 480, 500.0
READOUT = 0.1
SPEED = 20.0


def test_capture_time_round_trips_through_exif(tmp_path):
    import cv2

    ok, buf = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    app1 = exif_writer.exif_app1("m", "x", 8, 8, 4.0, 100.0, 30.0, -98.0, 100.0, time_s=3725.125)
    (tmp_path / "a.jpg").write_bytes(exif_writer.insert_app1(buf.tobytes(), app1))
    app1 = exif_writer.exif_app1("m", "x", 8, 8, 4.0, 100.0, 30.0, -98.0, 100.0)
    (tmp_path / "b.jpg").write_bytes(exif_writer.insert_app1(buf.tobytes(), app1))
    times = rs.capture_times(tmp_path, ["a.jpg", "b.jpg"])
    epoch = exif_writer.EPOCH.timestamp()
    assert list(times) == ["a.jpg"] and times["a.jpg"] - epoch == pytest.approx(3725.125, abs=1e-6)


def _serpentine() -> tuple[dict[str, np.ndarray], dict[str, float], dict[str, np.ndarray]]:
    """Two strips of 5 photos 40 m apart, flown east then west at SPEED: centres, times and
    the true velocities."""
    centres, times, vel = {}, {}, {}
    t = 0.0
    for k in range(10):
        strip, j = divmod(k, 5)
        x = 40.0 * (j if strip == 0 else 4 - j)
        c = np.array([x, 60.0 * strip, 100.0])
        if k:
            t += np.linalg.norm(c - centres[f"p{k - 1}"]) / SPEED
        centres[f"p{k}"], times[f"p{k}"] = c, t
        vel[f"p{k}"] = np.array([SPEED if strip == 0 else -SPEED, 0.0, 0.0])
    return centres, times, vel


def test_velocities_follow_each_strip_through_the_turns():
    centres, times, truth = _serpentine()
    vel = rs.velocities(centres, times)
    assert set(vel) == set(truth)
    for name, v in vel.items():  # the last of a strip and the first of the next: their strip's
        np.testing.assert_allclose(v, truth[name], atol=1e-9, err_msg=name)
    # a photo alone in time (more than MAX_GAP_S from any other) gets none
    far = {**times, "p9": times["p9"] + 10 * rs.MAX_GAP_S}
    assert "p9" not in rs.velocities(centres, far)


def _nadir(c: np.ndarray) -> pycolmap.Rigid3d:
    R = np.diag([1.0, -1.0, -1.0])  # looking down, image x east, image y south
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c)


def _model(rolling: bool) -> tuple[pycolmap.Reconstruction, dict[str, float]]:
    """The serpentine flight over flat ground, every observation made by a rolling shutter of
    READOUT (``rolling``) or a global one."""
    centres, times, vel = _serpentine()
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-60, 220, (4000, 2)), np.zeros(4000)]
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", F, W, H)
    rec.add_camera_with_trivial_rig(cam)
    obs: dict[int, list[tuple[int, int]]] = {}
    for i, name in enumerate(sorted(centres, key=lambda n: int(n[1:])), start=1):
        pose = _nadir(centres[name])
        R, t = pose.rotation.matrix(), pose.translation
        uv = np.array(cam.img_from_cam(X @ R.T + t))
        if rolling:  # each point seen from where the camera was when its row was read
            for _ in range(3):
                tau = READOUT * (uv[:, 1] / H - 0.5)
                moved = X[:, None, :] - (centres[name] + tau[:, None] * vel[name])[:, None, :]
                uv = np.array(cam.img_from_cam((moved[:, 0] @ R.T)))
        ok = np.flatnonzero((uv > 0).all(1) & (uv[:, 0] < W) & (uv[:, 1] < H))
        im = pycolmap.Image(name=name, camera_id=1, image_id=i, points2D=pycolmap.Point2DList(
            [pycolmap.Point2D(xy) for xy in uv[ok]]))
        rec.add_image_with_trivial_frame(im, pose)
        for j, p in enumerate(ok):
            obs.setdefault(int(p), []).append((i, j))
    add_tracks(rec, X, obs)
    return rec, times


def _error(rec: pycolmap.Reconstruction) -> float:
    rec.update_point_3d_errors()
    return rec.compute_mean_reprojection_error()


def test_the_correction_undoes_a_simulated_rolling_shutter():
    """At the true poses and points, a rolling shutter of 0.1 s at 20 m/s (2 m during the
    readout, 10 px here) leaves pixels of reprojection error; corrected, almost none, and the
    bundle adjustment keeps the model where it was."""
    rec, times = _model(rolling=True)
    before = _error(rec)
    assert before > 1.0
    centres = {im.name: im.projection_center() for im in rec.images.values()}
    done = rs.correct(rec, times, READOUT)
    assert done["photos_corrected"] == done["photos"] == 10
    assert done["median_speed"] == pytest.approx(SPEED, rel=1e-3)
    assert _error(rec) < 0.01 * before
    moved = [np.linalg.norm(im.projection_center() - centres[im.name]) for im in rec.images.values()]
    assert max(moved) < 0.05  # metres, of 2 m of motion during the readout
    assert rec.cameras[1].params[0] == pytest.approx(F, rel=1e-3)


def test_a_global_shutter_model_is_left_as_it_is_with_no_readout():
    rec, times = _model(rolling=False)
    assert _error(rec) < 1e-6
    done = rs.correct(rec, times, 0.0)
    assert done["median_shift_px"] == 0.0 and _error(rec) < 1e-6


def test_map_corrects_real_photos_from_their_exif_times(caliterra_recon, tmp_path):
    """``drkf-sfm map --rolling-shutter-readout`` on the real subset: every registered photo is
    corrected from its EXIF capture time (whole seconds there), the speed is a drone's, the
    model stays good; a readout out of range is a one-line user error."""
    import json

    from drkf_sfm import cli

    run = caliterra_recon
    out = tmp_path / "rs"
    args = ["map", str(run["images"]), "--database", str(run["out"] / "database.db"),
            "--output", str(out), "--no-ortho"]
    assert cli.main([*args, "--rolling-shutter-readout", "30"]) == 0
    report = json.loads((out / "report.json").read_text())
    done = report["rolling_shutter"]
    assert done["readout_s"] == 0.03 and done["photos_corrected"] == report["registered"]
    assert 1.0 < done["median_speed"] < 20.0  # m/s: the model is in metres (GPS priors)
    assert 0.0 < done["median_shift_px"] < 5.0
    assert report["verdict"]["verdict"] == "good"
    assert cli.main([*args, "--rolling-shutter-readout", "500"]) == 2
