"""Survey simulator: pixels agree with the ground truth, EXIF round-trips, seeds reproduce."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from drkf_sfm.errors import UserError
from drkf_sfm.sfm import exif, georef
from drkf_sfm.sim import Scene, SimConf, Truth, simulate, umeyama

SMALL = dict(width=192, height=144, texture="procedural")


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Colour at COLMAP pixel coordinates (top-left pixel centre at 0.5, 0.5)."""
    mx = (uv[:, 0] - 0.5).astype(np.float32)[None]
    my = (uv[:, 1] - 0.5).astype(np.float32)[None]
    return cv2.remap(img.astype(np.float32), mx, my, cv2.INTER_LINEAR)[0]


@pytest.mark.parametrize("camera,oblique", [("pinhole", 0.0), ("opencv", 25.0)])
def test_texture_lands_where_the_camera_model_projects_it(camera, oblique):
    """Ground points projected with pycolmap's own camera model (forward distortion) land on
    pixels showing the texture of those points; 2 px off they do not."""
    conf = SimConf(photos=6, camera=camera, oblique=oblique, yaw_jitter=5.0, seed=3, **SMALL)
    scene = Scene(conf)
    cam = scene.camera.pycolmap()
    rng = np.random.default_rng(0)
    for i in (0, 4):
        img = scene.render(i)
        R, c = scene.plan.R[i], scene.plan.centres[i]
        # ground points around the view centre's ground point
        look = c + R[2] * (conf.altitude / max(-R[2][2], 0.3))
        xy = look[:2] + rng.uniform(-0.25, 0.25, (400, 2)) * conf.altitude
        world = np.c_[xy, scene.terrain.height(xy[:, 0], xy[:, 1])]
        cam_pts = world @ R.T - R @ c
        uv = cam.img_from_cam(cam_pts)
        inside = (cam_pts[:, 2] > 0) & (uv[:, 0] > 3) & (uv[:, 1] > 3) \
            & (uv[:, 0] < conf.width - 3) & (uv[:, 1] < conf.height - 3)
        assert inside.sum() > 100
        uv, world = uv[inside], world[inside]
        expected = scene.texture.sample(world[:, 0], world[:, 1]) \
            * scene.terrain.shading(world[:, 0], world[:, 1])[:, None]
        err = np.abs(_bilinear(img, uv) - expected).mean()
        off = np.abs(_bilinear(img, uv + [2.0, 0.0]) - expected).mean()
        assert err < 4.0, (camera, i, err)   # sensor noise (std 2) + texel interpolation
        assert off > 3 * err, (camera, i, err, off)


def test_exif_round_trip_and_truth_file(tmp_path):
    conf = SimConf(photos=4, camera="opencv", seed=1, **SMALL)
    truth = simulate(conf, tmp_path / "s", progress=False)
    data = json.loads((tmp_path / "s" / "truth.json").read_text())
    assert len(truth.names) == 4 and data["camera"]["model"] == "OPENCV"
    for i, name in enumerate(truth.names):
        path = tmp_path / "s" / "images" / name
        tags = exif.read_exif(path)
        assert tags["Make"] == "drkf-sim" and tags["Model"].startswith("SIM-")
        lat, lon, alt = exif.gps_from_tags(tags)
        want = data["images"][i]["gps"]
        assert abs(lat - want[0]) < 1e-8 and abs(lon - want[1]) < 1e-8 and abs(alt - want[2]) < 1e-3
        # the EXIF GPS is the true centre plus the simulated error (std 1 m / 2 m)
        enu = georef.to_enu({"a": (lat, lon, alt)}, tuple(data["origin"]))["a"]
        assert np.linalg.norm(enu - truth.centres[i]) < 12
        prior = exif.camera_prior(path, "OPENCV", tags=tags)
        assert prior.has_prior_focal and not prior.rescaled
        assert (prior.width, prior.height) == (conf.width, conf.height)
        assert prior.focal == pytest.approx(data["camera"]["params"][0], rel=1e-4)
        # R, t and centre agree: x_cam = R x + t, centre = -R^T t
        R, t = np.array(data["images"][i]["R"]), np.array(data["images"][i]["t"])
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.allclose(-R.T @ t, truth.centres[i], atol=1e-6)
        lla = georef.enu_to_lla(truth.centres[i:i + 1], tuple(data["origin"]))[0]
        assert np.allclose(lla, data["images"][i]["centre_wgs84"], atol=1e-9)


def test_same_seed_same_bytes_resume_and_conf_check(tmp_path):
    conf = SimConf(photos=3, seed=7, **SMALL)
    a = simulate(conf, tmp_path / "a", progress=False)
    simulate(conf, tmp_path / "b", progress=False)
    for n in a.names:
        assert (tmp_path / "a/images" / n).read_bytes() == (tmp_path / "b/images" / n).read_bytes()
    other = simulate(SimConf(photos=3, seed=8, **SMALL), tmp_path / "c", progress=False)
    assert (tmp_path / "c/images" / other.names[0]).read_bytes() != \
        (tmp_path / "a/images" / a.names[0]).read_bytes()
    # resume: a lost photo is rendered again, identically
    first = (tmp_path / "a/images" / a.names[1]).read_bytes()
    (tmp_path / "a/images" / a.names[1]).unlink()
    simulate(conf, tmp_path / "a", progress=False)
    assert (tmp_path / "a/images" / a.names[1]).read_bytes() == first
    with pytest.raises(UserError, match="other settings"):
        simulate(SimConf(photos=4, seed=7, **SMALL), tmp_path / "a", progress=False)


def test_flight_plan_overlap_and_cli(tmp_path):
    from drkf_sfm.cli import main

    assert main(["simulate-survey", str(tmp_path / "s"), "--photos", "12", "--size", "96x72",
                 "--texture", "procedural", "--overlap", "0.8", "--sidelap", "0.6"]) == 0
    truth = Truth.load(tmp_path / "s")
    assert len(list((tmp_path / "s" / "images").glob("*.jpg"))) == 12
    gaps = np.linalg.norm(np.diff(truth.centres[:, :2], axis=0), axis=1)
    footprint_along = truth.altitude_m * 72 / truth.camera["params"][0]
    assert np.isclose(np.median(gaps), 0.2 * footprint_along, rtol=0.05)
    assert main(["simulate-survey", str(tmp_path / "t"), "--photos", "3",
                 "--texture", str(tmp_path / "missing")]) == 2
    with pytest.raises(UserError, match="evaluation survey"):
        Scene(SimConf(photos=2, width=96, height=72, texture="/x/caliterra/images"))


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    dst = 2.5 * src @ q.T + [1, -2, 3]
    s, rot, t = umeyama(src, dst)
    assert s == pytest.approx(2.5) and np.allclose(rot, q) and np.allclose(t, [1, -2, 3])
