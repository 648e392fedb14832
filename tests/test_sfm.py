"""Unit tests of the SfM building blocks: EXIF priors, the COLMAP import, geo-registration."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap
import pytest

from drkf_sfm.sfm import database, exif, georef

from conftest import CALITERRA, exif_segment as _exif_segment  # noqa: E402  (../shared beside the repository)
needs_data = pytest.mark.skipif(not CALITERRA.is_dir(), reason="caliterra dataset not present")

# Canon SX260 HS: 4.5 mm lens; the copies here are 1600x1200 with rescaled FocalPlane tags.
CALITERRA_FOCAL_PX = 4.5 * 6557.377049180328 / 25.4




def _resized_copy(src: Path, dst: Path, size: tuple[int, int], keep_exif: bool = True) -> Path:
    """Downscale ``src`` like a photo tool that keeps the original EXIF block unchanged."""
    small = cv2.resize(cv2.imread(str(src)), size, interpolation=cv2.INTER_AREA)
    ok, enc = cv2.imencode(".jpg", small)
    assert ok
    enc = enc.tobytes()
    data = enc[:2] + _exif_segment(src.read_bytes()) + enc[2:] if keep_exif else enc
    dst.write_bytes(data)
    return dst


# ---------------------------------------------------------------- EXIF
@needs_data
def test_gps_of_a_real_image_is_plausible():
    lat, lon, alt = exif.read_gps(CALITERRA / "IMG_9392.jpg")
    assert lat == pytest.approx(30.17, abs=0.01)
    assert lon == pytest.approx(-98.09, abs=0.01)   # West reference -> negative
    assert 250 < alt < 550


@needs_data
def test_camera_prior_of_a_real_image_matches_exif_focal():
    p = exif.camera_prior(CALITERRA / "IMG_9392.jpg")
    assert (p.width, p.height) == (1600, 1200)
    assert p.has_prior_focal and not p.rescaled
    assert p.focal == pytest.approx(CALITERRA_FOCAL_PX, rel=1e-6)
    assert p.make == "Canon" and "SX260" in p.model


@needs_data
def test_focal_prior_is_rescaled_for_a_resized_photo_with_stale_exif(tmp_path):
    small = _resized_copy(CALITERRA / "IMG_9392.jpg", tmp_path / "small.jpg", (800, 600))
    # pycolmap alone trusts the stale FocalPlane tags and gets the 1600 px focal...
    stale = pycolmap.infer_camera_from_image(str(small), pycolmap.ImageReaderOptions())
    assert stale.width == 800
    assert stale.mean_focal_length() == pytest.approx(CALITERRA_FOCAL_PX, rel=1e-6)
    # ...our prior compares the EXIF pixel size (1600) with the file's (800) and halves it.
    p = exif.camera_prior(small)
    assert p.rescaled and p.has_prior_focal
    assert p.focal == pytest.approx(CALITERRA_FOCAL_PX / 2, rel=1e-6)
    assert exif.read_gps(small) == exif.read_gps(CALITERRA / "IMG_9392.jpg")


def test_rescale_focal_on_tag_values():
    # 4000x3000 original tags, 1600x1200 file: factor 0.4
    assert exif.rescale_focal(2904.35, (4000, 3000), (1600, 1200)) == pytest.approx(1161.74)
    # a portrait export of the same photo: orientation must not matter
    assert exif.rescale_focal(2904.35, (4000, 3000), (1200, 1600)) == pytest.approx(1161.74)
    # same size, unknown size, or a crop (non-uniform factor): unchanged
    assert exif.rescale_focal(1000.0, (1600, 1200), (1600, 1200)) == 1000.0
    assert exif.rescale_focal(1000.0, None, (1600, 1200)) == 1000.0
    assert exif.rescale_focal(1000.0, (4000, 3000), (1600, 1600)) == 1000.0


def test_photo_without_exif_gets_fallback_focal_and_no_gps(tmp_path, caplog):
    path = tmp_path / "plain.jpg"
    cv2.imwrite(str(path), np.full((300, 400, 3), 128, np.uint8))
    assert exif.read_exif(path) == {}
    assert exif.read_gps(path) is None
    with caplog.at_level(logging.WARNING):
        p = exif.camera_prior(path)
    assert not p.has_prior_focal
    assert p.focal == pytest.approx(1.2 * 400)
    assert "no focal length" in caplog.text


def test_gps_tags_zero_missing_and_hemispheres():
    assert exif.gps_from_tags({}) is None
    zero = {"GPSLatitude": [0.0, 0.0, 0.0], "GPSLongitude": [0.0, 0.0, 0.0]}
    assert exif.gps_from_tags(zero) is None
    south_west = {"GPSLatitude": [33.0, 52.0, 4.8], "GPSLatitudeRef": "S",
                  "GPSLongitude": [151.0, 12.0, 36.0], "GPSLongitudeRef": "E",
                  "GPSAltitude": 12.5, "GPSAltitudeRef": 1}
    lat, lon, alt = exif.gps_from_tags(south_west)
    assert lat == pytest.approx(-(33 + 52 / 60 + 4.8 / 3600))
    assert lon == pytest.approx(151.21)
    assert alt == -12.5
    assert exif.gps_from_tags({"GPSLatitude": [1.0, 0.0, 0.0],
                               "GPSLongitude": [2.0, 0.0, 0.0]}) == (1.0, 2.0, None)


# ---------------------------------------------------------------- geo-registration
def test_collinear_tracks_are_refused_and_two_strips_are_not():
    t = np.linspace(0, 90, 10)
    line = np.stack([t, 0.3 * np.sin(t), 0.1 * t], axis=1)
    assert "collinear" in georef.degenerate_reason(line)
    strips = np.concatenate([line, line + [0, 25, 0]])
    assert georef.degenerate_reason(strips) is None
    assert "at least 3" in georef.degenerate_reason(line[:2])
    # one glitched fix far off the line decides neither way: the robust Sim3 ignores it
    assert "collinear" in georef.degenerate_reason(np.concatenate([line, [[40, 400, 9]]]))
    assert georef.degenerate_reason(np.concatenate([strips, [[40, 3000, 9]]])) is None


def _synthetic_model(enu: np.ndarray, model_from_enu: pycolmap.Sim3d | None = None
                     ) -> pycolmap.Reconstruction:
    """Nadir cameras at ENU ``enu`` (N, 3), then moved into a model frame by a similarity."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 1000.0, 1600, 1200))
    R = np.diag([1.0, -1.0, -1.0])  # camera z (viewing direction) = ENU down
    for i, c in enumerate(enu, start=1):
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"im{i}.jpg", camera_id=1, image_id=i),
            pycolmap.Rigid3d(np.hstack([R, (-R @ c)[:, None]])))
    if model_from_enu is not None:
        rec.transform(model_from_enu)
    return rec


def _unknown_similarity() -> pycolmap.Sim3d:
    q = np.array([0.1, -0.2, 0.3, 0.9])
    return pycolmap.Sim3d(0.25, pycolmap.Rotation3d(q / np.linalg.norm(q)),
                          np.array([5.0, -3.0, 2.0]))


def _two_strips(height: float = 60.0) -> np.ndarray:
    return np.array([[x, y, height] for y in (0.0, 25.0) for x in range(0, 80, 10)])


def _gps_of(enu: np.ndarray, origin) -> dict:
    return {f"im{i}.jpg": tuple(p) for i, p in enumerate(georef.enu_to_lla(enu, origin), 1)}


@pytest.mark.parametrize("vertical", ["auto", "gps", "level"])
def test_georegister_recovers_a_known_similarity_and_reports_origin(vertical):
    rng = np.random.default_rng(0)
    origin = (30.1713, -98.0896, 398.0)
    enu = _two_strips()
    gps = _gps_of(enu, origin)
    gps["im3.jpg"] = tuple(georef.enu_to_lla(enu[2] + [40.0, 0, 0], origin)[0])  # a wild fix
    rec = _synthetic_model(enu + rng.normal(0, 0.2, enu.shape), _unknown_similarity())

    geo = georef.georegister(rec, gps, origin=origin, max_error=5.0, vertical=vertical)
    assert geo.registered
    d = geo.to_dict()
    assert d["origin"] == {"lat": origin[0], "lon": origin[1], "alt": origin[2]}
    assert "ENU" in d["crs"] and "WGS84" in d["crs"]
    # exact GPS altitude: auto keeps the 3D fit (the altitude is consistent); level levels
    assert ("levelled" in d["vertical"]) == (vertical == "level")
    assert float(geo.sim.scale) == pytest.approx(4.0, rel=0.01)
    h = {n: r[0] for n, r in geo.residuals.items()}
    assert h.pop("im3.jpg") == pytest.approx(40.0, abs=1.5)   # the outlier did not pull the fit
    assert max(h.values()) < 1.0
    assert max(v for _, v in geo.residuals.values()) < 1.0
    assert geo.num_inliers == len(enu) - 1
    np.testing.assert_allclose(rec.find_image_with_name("im1.jpg").projection_center(),
                               enu[0], atol=1.0)
    assert geo.nadir_tilt_deg < 1.0


def test_drifting_gps_altitude_does_not_roll_a_nadir_model():
    # caliterra's trap: the second strip's EXIF altitude reads 15 m higher than the first,
    # although the drone flew level. A 3D fit rolls the model ~30 deg about the flight line.
    origin = (30.1713, -98.0896, 398.0)
    enu = _two_strips()
    drifted = enu + np.where(enu[:, 1:2] > 10, [0, 0, 15.0], [0, 0, 0.0])
    gps = _gps_of(drifted, origin)
    fitted = georef.georegister(_synthetic_model(enu, _unknown_similarity()), gps,
                                origin=origin, vertical="gps")
    assert fitted.nadir_tilt_deg > 20.0
    rec = _synthetic_model(enu, _unknown_similarity())
    geo = georef.georegister(rec, gps, origin=origin, vertical="auto")
    assert geo.registered and geo.nadir_tilt_deg < 0.5
    assert geo.stats()["horizontal_m"]["max"] < 0.1
    assert geo.stats()["vertical_m"]["median"] == pytest.approx(7.5, abs=0.1)
    z = [im.projection_center()[2] for im in rec.images.values()]
    assert max(z) - min(z) < 0.1


def test_consistent_altitude_keeps_a_slightly_tilted_survey():
    # a fixed wing flying 3 degrees nose-up over flat ground, exact GPS: the mean view is not
    # straight down, and the GPS altitude (consistent with the model) must set the tilt
    origin = (41.03, -83.30, 280.0)
    enu = _two_strips()
    tilt = pycolmap.Rotation3d(np.array([np.radians(3.0), 0.0, 0.0])).matrix()
    rec = _synthetic_model(enu)
    for im in list(rec.images.values()):
        c = im.projection_center()
        R = tilt @ im.cam_from_world().rotation.matrix()
        rec.images[im.image_id].frame.rig_from_world = pycolmap.Rigid3d(np.hstack([R, (-R @ c)[:, None]]))
    rec.transform(_unknown_similarity())
    geo = georef.georegister(rec, _gps_of(enu, origin), origin=origin, vertical="auto")
    assert "3D similarity" in geo.vertical
    assert geo.nadir_tilt_deg == pytest.approx(3.0, abs=0.1)
    assert max(v for _, v in geo.residuals.values()) < 0.05


def test_georegister_refuses_a_straight_track():
    enu = np.array([[x, 0.2 * (-1) ** i, 60.0] for i, x in enumerate(range(0, 100, 10))])
    origin = (30.17, -98.09, 400.0)
    rec = _synthetic_model(enu, _unknown_similarity())
    before = rec.find_image_with_name("im2.jpg").projection_center()
    geo = georef.georegister(rec, _gps_of(enu, origin), origin=origin)
    assert not geo.registered and "collinear" in geo.reason
    np.testing.assert_array_equal(rec.find_image_with_name("im2.jpg").projection_center(), before)


# ---------------------------------------------------------------- COLMAP import
def _write_hloc_files(tmp_path: Path, names: list[str], rng: np.random.Generator):
    """features.h5 / matches.h5 in hloc's own layout (float16 keypoints, int16 matches0)."""
    feats, matches, pairs = tmp_path / "feats.h5", tmp_path / "matches.h5", tmp_path / "pairs.txt"
    kps = {}
    with h5py.File(feats, "w") as f:
        for k, n in enumerate(names):
            num = 300 + 50 * k
            kp = (rng.uniform(0, 1, (num, 2)) * [1599, 1199]).astype(np.float16)
            kps[n] = kp.astype(np.float32)
            g = f.create_group(n)
            g["keypoints"] = kp
            g["descriptors"] = rng.normal(size=(128, num)).astype(np.float16)
            g["scores"] = rng.uniform(size=num).astype(np.float16)
            g["image_size"] = np.array([1600, 1200])
    written = {}
    # (a, b) stored as a/b; the last pair is listed reversed in pairs.txt to exercise the flip
    stored = [(names[0], names[1]), (names[0], names[2]), (names[1], names[2])]
    with h5py.File(matches, "w") as f:
        for a, b in stored:
            n0, n1 = len(kps[a]), len(kps[b])
            m0 = np.full(n0, -1, np.int16)
            idx0 = rng.choice(n0, 120, replace=False)
            m0[idx0] = rng.choice(n1, 120, replace=False)
            g = f.require_group(a).create_group(b)
            g["matches0"] = m0
            g["matching_scores0"] = np.where(m0 >= 0, 0.9, 0).astype(np.float16)
            i = np.sort(idx0)
            written[(a, b)] = np.stack([i, m0[i]], axis=1).astype(np.int64)
    listed = stored[:2] + [stored[2][::-1], stored[0]]   # + a reversed duplicate
    pairs.write_text("".join(f"{a} {b}\n" for a, b in listed))
    return feats, matches, pairs, kps, written


@needs_data
@pytest.mark.parametrize("camera_mode, num_cameras", [("per-camera", 1), ("per-image", 3)])
def test_database_round_trip_of_hloc_files(tmp_path, camera_mode, num_cameras):
    images = tmp_path / "images"
    images.mkdir()
    names = ["IMG_9392.jpg", "IMG_9393.jpg", "IMG_9394.jpg"]
    for n in names:
        shutil.copy(CALITERRA / n, images / n)
    feats, matches, pairs, kps, written = _write_hloc_files(tmp_path, names,
                                                            np.random.default_rng(1))
    db_path = database.import_features(images, tmp_path / "db.db", feats, matches, pairs,
                                       camera_mode=camera_mode, gps_std=(5.0, 20.0))

    gps = {n: exif.read_gps(images / n) for n in names}
    enu = georef.to_enu(gps, georef.enu_origin(gps))
    with pycolmap.Database.open(str(db_path)) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        assert sorted(ids) == names
        assert db.num_cameras() == num_cameras
        for cam in db.read_all_cameras():
            assert cam.model.name == database.DEFAULT_CAMERA_MODEL == "OPENCV"
            assert cam.has_prior_focal_length and not np.any(cam.params[4:])  # no distortion yet
            assert cam.mean_focal_length() == pytest.approx(CALITERRA_FOCAL_PX, rel=1e-6)
        for n in names:
            got = db.read_keypoints(ids[n])
            np.testing.assert_array_equal(got[:, :2], kps[n] + np.float32(0.5))
        for (a, b), m in written.items():
            np.testing.assert_array_equal(db.read_matches(ids[a], ids[b]).astype(np.int64), m)
        assert db.num_matched_image_pairs() == 3   # duplicates in pairs.txt dropped
        priors = {p.corr_data_id.id: p for p in db.read_all_pose_priors()}
        assert len(priors) == 3
        for n in names:
            p = priors[ids[n]]
            assert p.coordinate_system == pycolmap.PosePriorCoordinateSystem.CARTESIAN
            np.testing.assert_allclose(p.position, enu[n], atol=1e-6)
            np.testing.assert_allclose(p.position_covariance, np.diag([25.0, 25.0, 400.0]))
        # random matches: verification must have rejected them (and not crashed)
        assert db.num_inlier_matches() < 60


@needs_data
def test_import_without_priors_other_camera_model_and_bad_options(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    names = ["IMG_9392.jpg", "IMG_9393.jpg", "IMG_9394.jpg"]
    for n in names:
        shutil.copy(CALITERRA / n, images / n)
    feats, matches, pairs, *_ = _write_hloc_files(tmp_path, names, np.random.default_rng(2))
    db_path = database.import_features(images, tmp_path / "db.db", feats, matches, pairs,
                                       gps_std=None, camera_model="SIMPLE_RADIAL")
    with pycolmap.Database.open(str(db_path)) as db:
        assert db.num_pose_priors() == 0 and db.num_images() == 3
        assert [c.model.name for c in db.read_all_cameras()] == ["SIMPLE_RADIAL"]
    from drkf_sfm.errors import UserError
    with pytest.raises(UserError, match="camera mode"):
        database.import_features(images, tmp_path / "db2.db", feats, matches, pairs,
                                 camera_mode="auto")
    with pytest.raises(UserError, match="camera model"):
        database.import_features(images, tmp_path / "db2.db", feats, matches, pairs,
                                 camera_model="BROWN")


def test_suspect_images_flag_far_off_cameras_only():
    """One camera 600 m from its GPS among ones within ~10 m is flagged (seneca had one)."""
    res = {f"{i}.jpg": (2.0 + i % 5, 1.0) for i in range(40)}
    res["bad.jpg"] = (597.6, 70.0)
    res["edge.jpg"] = (60.0, 3.0)   # far for this survey, but under the 100 m floor
    geo = georef.GeoResult((0.0, 0.0, 0.0), True, residuals=res)
    assert geo.suspects() == ["bad.jpg"]
    assert georef.GeoResult(None, False).suspects() == []


def _turn_camera(rec: pycolmap.Reconstruction, name: str, R: np.ndarray) -> None:
    """Give image ``name`` the world-to-camera rotation ``R``, keeping its centre."""
    im = rec.find_image_with_name(name)
    c = im.projection_center()
    rec.frames[im.frame_id].rig_from_world = pycolmap.Rigid3d(np.hstack([R, (-R @ c)[:, None]]))


def test_nadir_test_ignores_one_misregistered_camera_but_not_an_oblique_survey():
    enu = _two_strips()
    rec = _synthetic_model(enu)
    names = sorted(im.name for im in rec.images.values())
    # one camera (as seneca's IMG_0482) registered looking 77 degrees off
    tilt = pycolmap.Rotation3d(np.array([np.radians(77.0), 0.0, 0.0])).matrix()
    _turn_camera(rec, "im5.jpg", tilt @ rec.find_image_with_name("im5.jpg").cam_from_world().rotation.matrix())
    down = georef.nadir_down(rec, names)
    assert down is not None and np.degrees(np.arccos(-down[2])) < 1e-6  # the others' down
    # a survey whose cameras look two ways (half tilted 80 degrees) is not nadir
    tilt = pycolmap.Rotation3d(np.array([0.0, np.radians(80.0), 0.0])).matrix()
    for i in range(1, len(enu) + 1, 2):
        _turn_camera(rec, f"im{i}.jpg", tilt @ np.diag([1.0, -1.0, -1.0]))
    assert georef.nadir_down(rec, names) is None
