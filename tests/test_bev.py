"""DiverseBEV: in-plane angle, pair selection, synthetic roll, depth, pose mAA, bev.json, build+eval."""

from __future__ import annotations

import hashlib
import importlib
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from drkf_sfm.bench import bev, pose
from drkf_sfm.errors import UserError

# x east, y south, z down: a nadir camera whose image top points north
NADIR = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])


def world_yaw(deg: float) -> np.ndarray:
    """Rotation about the world up axis."""
    return bev.rotz(deg)


def nadir_camera(yaw_deg: float, center: np.ndarray, tilt: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world of a downward camera with heading ``yaw_deg`` (and optional tilt)."""
    R = NADIR @ world_yaw(yaw_deg).T
    if tilt is not None:
        R = pycolmap.Rotation3d(np.radians(tilt)).matrix() @ R
    return R, -R @ np.asarray(center, np.float64)


def _matcher():
    """The project's matcher (the same one every benchmark uses)."""
    from drkf_sfm.matching.match import mutual_nn
    return mutual_nn


# --- in-plane angle ------------------------------------------------------------------------

@pytest.mark.parametrize("yaw", [0.0, 7.5, 90.0, 179.0, 180.0, 263.0, 359.5])
def test_inplane_angle_is_the_yaw_difference(yaw):
    R0, _ = nadir_camera(31.0, [0, 0, 60])
    R1, _ = nadir_camera(31.0 + yaw, [20, 5, 62])
    assert bev.inplane_angle_deg(R0, R1) == pytest.approx(yaw % 360, abs=1e-9)
    # swapping the cameras gives 360 - yaw
    assert bev.inplane_angle_deg(R1, R0) == pytest.approx((360 - yaw) % 360, abs=1e-9)
    # a roll about camera 1's own axis adds exactly
    assert bev.inplane_angle_deg(R0, bev.rotz(40.0) @ R1) == pytest.approx((yaw + 40) % 360, abs=1e-9)


def test_inplane_angle_robust_to_tilt_and_world_frame():
    rng = np.random.default_rng(3)
    for _ in range(20):
        yaw = rng.uniform(0, 360)
        R0, _ = nadir_camera(10.0, [0, 0, 60], tilt=np.r_[rng.normal(0, 3, 2), 0.0])
        R1, _ = nadir_camera(10.0 + yaw, [30, 0, 60], tilt=np.r_[rng.normal(0, 3, 2), 0.0])
        a = bev.inplane_angle_deg(R0, R1)
        assert 0 <= a < 360
        # a tilt (not a roll) of a few degrees changes the angle only to second order
        assert min(abs(a - yaw), 360 - abs(a - yaw)) < 1.5
        W = pycolmap.Rotation3d(rng.normal(0, 1, 3)).matrix()  # any world frame
        assert bev.inplane_angle_deg(R0 @ W, R1 @ W) == pytest.approx(a, abs=1e-9)


def test_bins():
    assert bev.num_bins(10) == 36 and bev.num_bins(22.5) == 16 and bev.num_bins(7) == 52
    assert [bev.bin_index(a, 10) for a in (0, 9.999, 10, 355, 359.999)] == [0, 0, 1, 35, 35]
    assert bev.bin_index(359.9, 7) == 51  # the last, narrower bin
    assert bev.bin_label(3, 22.5) == "67.5"
    with pytest.raises(UserError):
        bev.num_bins(0)


# --- pair selection ------------------------------------------------------------------------

def _views(n: int = 12, spacing: float = 10.0) -> dict[str, bev.View]:
    """Cameras on a line, ``spacing`` m apart, yaw 0 / 180 alternating by pairs of strips;
    neighbours closer than 5 images share points."""
    K = np.array([[300.0, 0, 159.5], [0, 300, 119.5], [0, 0, 1]])
    views = {}
    for i in range(n):
        R, t = nadir_camera(0.0 if i % 2 == 0 else 180.0 + i, [i * spacing, 0, 60])
        ids = frozenset(range(i * 20, i * 20 + 100))  # i and j share 100 - 20 |i - j| points
        views[f"img{i:02d}"] = bev.View(f"img{i:02d}", K, R, t, 320, 240, ids)
    return views


def test_candidates_follow_distance_and_covisibility():
    views = _views()
    cands = bev.candidate_pairs(views, min_dist=20, max_dist=40, min_covisible=30)
    got = {(c.image0, c.image1) for c in cands}
    # |i - j| in 2..4 (20..40 m, inclusive) and shared 100 - 20|i-j| >= 30 -> |i - j| <= 3
    want = {(f"img{i:02d}", f"img{j:02d}") for i in range(12) for j in range(i + 1, 12)
            if 2 <= j - i <= 3}
    assert got == want
    for c in cands:
        assert c.image0 < c.image1
        assert 20 - 1e-9 <= c.distance_m <= 40 + 1e-9
        assert c.covisible == 100 - 20 * (int(c.image1[3:]) - int(c.image0[3:]))
    with pytest.raises(UserError):
        bev.candidate_pairs(views, min_dist=50, max_dist=20)


def _cands(n: int, seed: int = 0) -> list[bev.Candidate]:
    rng = np.random.default_rng(seed)
    return [bev.Candidate(f"a{i:03d}", f"b{i:03d}", float(rng.uniform(0, 360)), 30.0, 50)
            for i in range(n)]


def test_sampling_caps_bins_and_is_seeded():
    cands = _cands(400)
    sel = bev.sample_pairs(cands, bin_deg=30, pairs_per_bin=5, seed=1)
    bins = [bev.bin_index(c.rotation_deg, 30) for c in sel]
    assert all(bins.count(k) == 5 for k in range(12))  # ~33 candidates per bin, capped
    assert len(set(sel)) == len(sel)  # without replacement
    again = bev.sample_pairs(list(reversed(cands)), bin_deg=30, pairs_per_bin=5, seed=1)
    assert again == sel  # input order does not matter, seed does
    other = bev.sample_pairs(cands, bin_deg=30, pairs_per_bin=5, seed=2)
    assert other != sel
    few = bev.sample_pairs(cands[:6], bin_deg=30, pairs_per_bin=5, seed=0)
    assert sorted(few, key=lambda c: c.image0) == sorted(cands[:6], key=lambda c: c.image0)


def test_synthetic_plan_fills_every_bin():
    real = [c for c in _cands(60) if c.rotation_deg < 20 or 170 <= c.rotation_deg < 190]
    sel = bev.sample_pairs(real, bin_deg=10, pairs_per_bin=3, seed=0)
    plans = bev.plan_synthetic(real, sel, bin_deg=10, pairs_per_bin=3, seed=0)
    total = [0] * 36
    for c in sel:
        total[bev.bin_index(c.rotation_deg, 10)] += 1
    for p in plans:
        assert bev.bin_index(p.target_deg, 10) == p.bin
        assert p.target_deg == pytest.approx((p.source.rotation_deg + p.roll_deg) % 360, abs=1e-9)
        total[p.bin] += 1
    assert total == [3] * 36
    assert plans == bev.plan_synthetic(real, sel, bin_deg=10, pairs_per_bin=3, seed=0)


# --- synthetic roll ------------------------------------------------------------------------

@pytest.mark.parametrize("phi", [37.0, 90.0, 180.0, 251.3])
@pytest.mark.parametrize("fy", [300.0, 320.0])
def test_rolled_camera_projects_onto_rolled_picture(phi, fy):
    rng = np.random.default_rng(0)
    w, h = 320, 240
    K = np.array([[300.0, 0, 150.3], [0, fy, 121.7], [0, 0, 1]])
    R, t = nadir_camera(12.0, [3, 4, 60], tilt=[2, -1, 0])
    K2, R2, t2, size, A = bev.roll_camera(K, R, t, w, h, phi)
    # the picture: smooth texture, rolled onto the expanded canvas
    img = cv2.GaussianBlur(rng.integers(0, 256, (h, w)).astype(np.uint8), (0, 0), 2.5)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    rolled = bev.roll_image(img, A, size)
    assert rolled.shape == (size[1], size[0])
    # nothing is cut: every source corner lands on the canvas
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    c2 = corners @ A[:, :2].T + A[:, 2]
    assert (c2 >= -0.5 - 1e-6).all() and (c2[:, 0] <= size[0] - 0.5 + 1e-6).all() \
        and (c2[:, 1] <= size[1] - 0.5 + 1e-6).all()
    # 3D points seen by the camera: the new camera puts them on the rolled pixel ...
    uv = rng.uniform([20, 20], [w - 20, h - 20], (200, 2))
    X = (np.c_[uv, np.ones(200)] @ np.linalg.inv(K).T * 60 - t) @ R
    uv2, z2 = bev.project(K2, R2, t2, X)
    np.testing.assert_allclose(uv2, uv @ A[:, :2].T + A[:, 2], atol=1e-8)
    np.testing.assert_allclose(z2, 60.0, atol=1e-8)
    # ... and the rolled picture shows there what the original shows at uv
    def sample(im, p):
        return cv2.remap(im.astype(np.float32), p[:, 0].astype(np.float32).reshape(-1, 1),
                         p[:, 1].astype(np.float32).reshape(-1, 1), cv2.INTER_LINEAR).ravel()
    diff = np.abs(sample(img, uv) - sample(rolled, uv2))
    assert diff.mean() < 1.5
    assert np.abs(sample(img, uv) - sample(rolled, uv2 + 1.0)).mean() > 3 * diff.mean()
    # the centre and the pair angle follow
    np.testing.assert_allclose(-R2.T @ t2, -R.T @ t, atol=1e-9)
    R0, _ = nadir_camera(50.0, [0, 0, 60])
    a = bev.inplane_angle_deg(R0, R)
    assert bev.inplane_angle_deg(R0, R2) == pytest.approx((a + phi) % 360, abs=1e-9)


# --- depth ---------------------------------------------------------------------------------

def test_sparse_depth_and_reprojection():
    K = np.array([[300.0, 0, 159.5], [0, 300, 119.5], [0, 0, 1]])
    R0, t0 = nadir_camera(0.0, [0, 0, 60])
    R1, t1 = nadir_camera(75.0, [25, 0, 61])
    rng = np.random.default_rng(1)
    X = np.c_[rng.uniform(-20, 40, (3000, 2)), rng.uniform(0, 3, 3000)]
    depth = bev.sparse_depth(K, R0, t0, 320, 240, X)
    assert depth.dtype == np.float32 and depth.shape == (240, 320)
    uv, z = bev.project(K, R0, t0, X)
    inside = (uv > -0.5).all(1) & (uv[:, 0] < 319.5) & (uv[:, 1] < 239.5)
    r, c = np.floor(uv[inside, 1] + 0.5).astype(int), np.floor(uv[inside, 0] + 0.5).astype(int)
    assert (depth[r, c] <= z[inside] + 1e-4).all()  # the nearest point wins the pixel
    # two points on one pixel: the nearer one is kept
    two = bev.sparse_depth(K, R0, t0, 320, 240, np.array([[0, 0, 0.0], [0, 0, 10.0]]))
    assert two.max() == pytest.approx(50.0) and (two > 0).sum() == 1
    # exact correspondences reproject to ~0 px with the depth of their own pixel
    cams = [{"K": K, "R": R0, "t": t0}, {"K": K, "R": R1, "t": t1}]
    pick = np.flatnonzero(inside)[:200]
    own = depth[np.floor(uv[pick, 1] + 0.5).astype(int), np.floor(uv[pick, 0] + 0.5).astype(int)]
    keep = pick[np.isclose(own, z[pick], atol=1e-4)]
    uv1, _ = bev.project(K, R1, t1, X[keep])
    err = bev.reprojection_errors(uv[keep], uv1, depth, *cams, radius=0.0)
    assert np.nanmax(err) < 1e-3 and np.isfinite(err).all()
    # no depth near a keypoint -> NaN (skipped)
    empty = np.zeros_like(depth)
    assert np.isnan(bev.reprojection_errors(uv[keep], uv1, empty, *cams)).all()


def test_depth_file_round_trip(tmp_path):
    d = np.zeros((5, 7), np.float32)
    d[2, 3] = 42.5
    bev.save_depth(tmp_path / "x" / "d.npz", d)
    np.testing.assert_array_equal(bev.load_depth(tmp_path / "x" / "d.npz"), d)
    got = bev.depth_at(d, np.array([[3.0, 2.0], [5.0, 2.0], [0.0, 0.0]]), radius=2.5)
    assert got[:2].tolist() == [42.5, 42.5] and np.isnan(got[2])
    assert np.isnan(bev.depth_at(d, np.array([[0.0, 0.0]]), radius=2.5)).all()


# --- pose errors and mAA -------------------------------------------------------------------

def test_pose_errors_of_known_size():
    R, _ = nadir_camera(30.0, [0, 0, 0])
    assert pose.rotation_error_deg(R, R) == pytest.approx(0, abs=1e-6)
    assert pose.rotation_error_deg(R, bev.rotz(3.0) @ R) == pytest.approx(3.0, abs=1e-9)
    t = np.array([30.0, 0, 0])
    for deg in (0.0, 2.0, 90.0):
        est = bev.rotz(deg) @ t / 7.0  # any scale: only the direction counts
        chord = 2 * 30 * math.sin(math.radians(deg) / 2)
        assert pose.translation_error_m(t, est) == pytest.approx(chord, abs=1e-9)
    assert pose.translation_error_m(t, np.zeros(3)) == math.inf
    assert pose.pose_errors(R, t, None) == (math.inf, math.inf)


def test_maa_known_answers():
    perfect = pose.pose_maa([0.0] * 5, [0.0] * 5)
    assert perfect == {"maa_rot": 1.0, "maa_trans": 1.0, "maa_both": 1.0, "n_pairs": 5}
    # accurate at 10, 8 (3..10), 5 (6..10) and 0 of the 10 thresholds
    er, et = [0.5, 2.5, 5.5, math.inf], [9.5, 0.2, 0.2, math.inf]
    m = pose.pose_maa(er, et)
    assert m["maa_rot"] == pytest.approx((10 + 8 + 5 + 0) / 40)
    assert m["maa_trans"] == pytest.approx((1 + 10 + 10 + 0) / 40)
    assert m["maa_both"] == pytest.approx((1 + 8 + 5 + 0) / 40)
    # strictly below: an error equal to a threshold does not count at that threshold
    assert pose.accuracy_curve([3.0], pose.THRESHOLDS_DEG)[2] == 0.0
    assert pose.pose_maa([], [])["maa_rot"] == 0.0
    with pytest.raises(ValueError):
        pose.pose_maa([1.0], [1.0, 2.0])


def test_summary_per_bin():
    recs = [{"err_rot": 0.1, "err_trans": 0.1, "rotation_deg": 5.0, "synthetic": False,
             "n_matches": 10, "n_inliers": 8},
            {"err_rot": None, "err_trans": None, "rotation_deg": 185.0, "synthetic": True,
             "n_matches": 3, "n_inliers": 0}]
    s = bev.summarize(recs, bin_deg=10)
    assert s["maa_both"] == pytest.approx(0.5) and s["failed"] == 1
    assert s["per_bin"]["0"]["maa_both"] == 1.0 and s["per_bin"]["180"]["maa_both"] == 0.0
    assert set(s["per_bin"]) == {"0", "180"}
    assert s["by_source"]["real"]["maa_rot"] == 1.0 and s["by_source"]["synthetic"]["maa_rot"] == 0.0
    assert len(s["curves"]["both"]) == 10


def test_pose_estimation_recovers_known_relative_pose():
    rng = np.random.default_rng(0)
    K0 = np.array([[1100.0, 0, 799.5], [0, 1100, 599.5], [0, 0, 1]])
    K1 = np.array([[1000.0, 0, 700.0], [0, 1000, 650.0], [0, 0, 1]])
    R0, t0 = nadir_camera(20.0, [0, 0, 70], tilt=[3, 1, 0])
    R1, t1 = nadir_camera(157.0, [28, 9, 72], tilt=[-2, 2, 0])
    # ground with relief (a planar scene is a degenerate case of no interest here)
    X = np.c_[rng.uniform(-15, 40, (600, 2)), rng.uniform(0, 12, 600)]
    x0, z0 = bev.project(K0, R0, t0, X)
    x1, z1 = bev.project(K1, R1, t1, X)
    x0 += rng.normal(0, 0.3, x0.shape)
    x1 += rng.normal(0, 0.3, x1.shape)
    bad = rng.random(len(X)) < 0.3  # 30 % outliers
    x1[bad] = rng.uniform(0, 1500, (bad.sum(), 2))
    est = pose.estimate_relative_pose(x0, x1, K0, K1, (1600, 1200), (1400, 1300))
    assert est is not None
    R_gt, t_gt = pose.relative_pose(R0, t0, R1, t1)
    assert np.linalg.norm(t_gt) == pytest.approx(np.linalg.norm(-R0.T @ t0 + R1.T @ t1))
    assert pose.rotation_error_deg(R_gt, est.R) < 0.5
    assert pose.translation_error_m(t_gt, est.t) < 1.0
    assert est.inliers[~bad].mean() > 0.9
    assert pose.estimate_relative_pose(x0[:5], x1[:5], K0, K1) is None


# --- bev.json ------------------------------------------------------------------------------

def _tiny_bev() -> dict:
    K = np.array([[300.0, 0, 159.5], [0, 300, 119.5], [0, 0, 1]])
    R0, t0 = nadir_camera(0.0, [0, 0, 60])
    R1, t1 = nadir_camera(180.0, [25, 0, 60])
    return {"images": {"a.jpg": bev.image_entry(K, R0, t0, "undistorted/images/a.jpg", "depth/a.npz"),
                       "b.jpg": bev.image_entry(K, R1, t1, "undistorted/images/b.jpg", None)},
            "pairs": [{"image0": "a.jpg", "image1": "b.jpg", "rotation_deg": 180.0,
                       "distance_m": 25.0, "synthetic": False}],
            "meta": {"origin": {"lat": 1.0, "lon": 2.0, "alt": 3.0}, "options": {"bin_deg": 10.0}}}


def test_bev_json_round_trip_and_schema(tmp_path):
    data = _tiny_bev()
    bev.write_bev(tmp_path / "bev.json", data)
    back = bev.load_bev(tmp_path)
    assert back == json.loads(json.dumps(data))
    assert set(back) == {"images", "pairs", "meta"}
    assert set(back["images"]["a.jpg"]) == set(bev.IMAGE_KEYS)
    np.testing.assert_allclose(back["images"]["b.jpg"]["center"], [25, 0, 60], atol=1e-9)
    for breakage in (lambda d: d["pairs"][0].update(extra=1),
                     lambda d: d["images"]["a.jpg"].pop("depth"),
                     lambda d: d["pairs"][0].update(rotation_deg=360.0),
                     lambda d: d["pairs"][0].update(image1="zz.jpg"),
                     lambda d: d["images"]["a.jpg"].update(K=[[1, 0], [0, 1]]),
                     lambda d: d.update(more=1)):
        bad = json.loads(json.dumps(data))
        breakage(bad)
        with pytest.raises(UserError):
            bev.write_bev(tmp_path / "bad.json", bad)
    with pytest.raises(UserError):
        bev.load_bev(tmp_path / "missing")


# --- build + evaluate on a rendered survey (no SfM) -----------------------------------------

GSD = 0.05  # m per orthophoto pixel


def _ortho(rng: np.random.Generator) -> np.ndarray:
    """A textured ground (100 x 100 m): blobs at several scales, so SIFT finds keypoints."""
    n = int(100 / GSD)
    img = np.zeros((n, n), np.float32)
    for sigma, amp in ((40, 1.0), (12, 0.8), (4, 0.6)):
        img += amp * cv2.GaussianBlur(rng.normal(0, 1, (n, n)).astype(np.float32), (0, 0), sigma)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def _render(ortho: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, w: int, h: int
            ) -> np.ndarray:
    """Picture of the ground z = 0 (K in (0, 0)-centred pixels)."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R  # world directions
    C = -R.T @ t
    s = -C[2] / rays[..., 2]
    X, Y = C[0] + s * rays[..., 0], C[1] + s * rays[..., 1]
    mx = ((X + 50) / GSD - 0.5).astype(np.float32)
    my = ((50 - Y) / GSD - 0.5).astype(np.float32)
    return cv2.remap(ortho, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _fake_survey(root: Path) -> tuple[Path, callable]:
    """Two strips of nadir pictures flown in opposite directions and a matching COLMAP model;
    returns the image folder and a stand-in for ``reconstruct.main``."""
    rng = np.random.default_rng(0)
    ortho = _ortho(rng)
    w, h, f = 320, 240, 280.0
    K = np.array([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1]])
    poses = {}
    for k, y in enumerate(range(-12, 13, 8)):
        poses[f"s1_{k}.png"] = nadir_camera(0.0 + rng.normal(0, 2), [-8 + rng.normal(0, 0.5), y, 40])
        poses[f"s2_{k}.png"] = nadir_camera(180.0 + rng.normal(0, 2), [8 + rng.normal(0, 0.5), -y, 40])
    images = root / "images"
    images.mkdir(parents=True)
    for name, (R, t) in poses.items():
        cv2.imwrite(str(images / name), _render(ortho, K, R, t, w, h))

    def fake_reconstruct(image_dir, output_dir, **kwargs):
        rec = pycolmap.Reconstruction()
        cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=w, height=h,
                              params=[f, w / 2, h / 2, 0.0], camera_id=1)
        rec.add_camera_with_trivial_rig(cam)
        X = np.c_[rng.uniform(-30, 30, (1500, 2)), np.zeros(1500)]
        obs = {}
        for i, (name, (R, t)) in enumerate(sorted(poses.items()), start=1):
            uv, z = bev.project(K, R, t, X)
            ok = np.flatnonzero((uv > 0).all(1) & (uv[:, 0] < w - 1) & (uv[:, 1] < h - 1))
            im = pycolmap.Image(name=name, points2D=pycolmap.Point2DList(
                [pycolmap.Point2D(xy + 0.5) for xy in uv[ok]]), camera_id=1, image_id=i)
            rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
            for j, p in enumerate(ok):
                obs.setdefault(int(p), []).append((i, j))
        add_tracks(rec, X, obs)
        out = Path(output_dir) / "sparse" / "0"
        out.mkdir(parents=True, exist_ok=True)
        rec.write(str(out))
        (Path(output_dir) / "report.json").write_text(json.dumps({"georegistration": {
            "registered": True, "crs": "local ENU", "origin": {"lat": 30.0, "lon": -98.0, "alt": 300.0},
            "residuals": {}}}))
        return rec

    return images, fake_reconstruct


def _sample(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    return cv2.remap(img.astype(np.float32), uv[:, 0].astype(np.float32).reshape(-1, 1),
                     uv[:, 1].astype(np.float32).reshape(-1, 1), cv2.INTER_LINEAR).ravel()


def test_build_and_evaluate_rendered_survey(tmp_path):
    images, fake = _fake_survey(tmp_path)
    opts = bev.BuildOptions(min_dist=10, max_dist=30, bin_deg=30, pairs_per_bin=2, seed=0,
                            synthetic_roll=True, min_covisible=20)
    data = bev.build(images, tmp_path / "bev", opts, reconstruct=fake)
    root = tmp_path / "bev"
    assert (root / "pairs_per_bin.png").is_file()
    assert bev.load_bev(root) == json.loads((root / "bev.json").read_text())
    meta = data["meta"]
    assert meta["counts_per_bin"] == {bev.bin_label(k, 30): 2 for k in range(12)}
    real = [p for p in data["pairs"] if not p["synthetic"]]
    assert real and all(bev.bin_index(p["rotation_deg"], 30) in (0, 5, 6, 11) for p in real)
    assert meta["num_synthetic_pairs"] == 24 - len(real)
    # photo-consistency of the exported ground truth: a ground point looks the same in both
    # pictures of every pair (real and rolled), and not when K is off by half a pixel
    X = np.c_[np.random.default_rng(5).uniform(-20, 20, (400, 2)), np.zeros(400)]
    for p in data["pairs"]:
        c0, c1 = data["images"][p["image0"]], data["images"][p["image1"]]
        i0 = cv2.imread(str(root / c0["file"]), cv2.IMREAD_GRAYSCALE)
        i1 = cv2.imread(str(root / c1["file"]), cv2.IMREAD_GRAYSCALE)
        uv0, _ = bev.project(c0["K"], c0["R"], c0["t"], X)
        uv1, _ = bev.project(c1["K"], c1["R"], c1["t"], X)
        ok = ((uv0 > 2).all(1) & (uv0 < np.array(i0.shape[::-1]) - 3).all(1)
              & (uv1 > 2).all(1) & (uv1 < np.array(i1.shape[::-1]) - 3).all(1))
        if p["synthetic"]:  # the rolled canvas has black corners
            ok &= _sample(i1, uv1) > 0
        assert ok.sum() > 20
        good = np.abs(_sample(i0, uv0[ok]) - _sample(i1, uv1[ok])).mean()
        off = np.abs(_sample(i0, uv0[ok]) - _sample(i1, uv1[ok] + 0.5)).mean()
        assert good < 4.0 and good < 0.5 * off, (p, good, off)
        assert p["distance_m"] == pytest.approx(np.linalg.norm(np.subtract(c0["center"], c1["center"])))
        assert p["rotation_deg"] == pytest.approx(bev.inplane_angle_deg(c0["R"], c1["R"]))
    # a second build reuses the undistortion and rolled pictures and gives the same file
    again = bev.build(images, tmp_path / "bev", opts, reconstruct=fake, plot=False)
    assert again["pairs"] == data["pairs"]

    res = bev.evaluate(root, "sift", tmp_path / "res", max_keypoints=1024, matcher=_matcher(),
                       progress=False, num_pictures=2)
    e = res["sift"]
    for k in ("maa_rot", "maa_trans", "maa_both"):
        assert 0.0 <= e[k] <= 1.0
    assert e["n_pairs"] == 24 and set(e["per_bin"]) == set(meta["counts_per_bin"])
    assert e["maa_rot"] > 0.3  # SIFT handles these textured, rotated views
    assert json.loads((tmp_path / "res" / "results.json").read_text())["sift"]["n_pairs"] == 24
    assert (tmp_path / "res" / "curves.png").is_file()
    assert len(list((tmp_path / "res" / "matches" / "sift").glob("*.jpg"))) == 2
    # unavailable optional peers are skipped with a notice, not an error
    try:
        from drkf_sfm.features.extractors import available_extractors
        missing = [n for n, ok in available_extractors().items() if not ok]
    except ImportError:
        missing = []
    if missing:
        res2 = bev.evaluate(root, f"sift,{missing[0]}", tmp_path / "res", max_keypoints=1024,
                            matcher=_matcher(), progress=False, plot=False, max_pairs=2)
        assert missing[0] not in res2 and "sift" in res2


def _build_one_per_bin(tmp_path: Path) -> None:
    """``tmp_path/bev`` from the rendered survey, one pair per 30-degree bin, no figures."""
    images, fake = _fake_survey(tmp_path)
    opts = bev.BuildOptions(min_dist=10, max_dist=30, bin_deg=30, pairs_per_bin=1, seed=0,
                            min_covisible=20)
    bev.build(images, tmp_path / "bev", opts, reconstruct=fake, plot=False)


def test_evaluation_resumes_from_pair_cache(tmp_path, monkeypatch):
    """A second run (other output folder, shared cache) scores no pair again and agrees."""
    _build_one_per_bin(tmp_path)
    kw = dict(max_keypoints=512, matcher=_matcher(), progress=False, plot=False,
              cache_dir=tmp_path / "cache")
    first = bev.evaluate(tmp_path / "bev", "sift", tmp_path / "res1", **kw)["sift"]
    assert first["pairs_reused_from_cache"] == 0 and first["n_pairs"] > 0

    def no_ransac(*a, **k):
        raise AssertionError("a cached pair was scored again")
    monkeypatch.setattr(pose, "estimate_relative_pose", no_ransac)
    second = bev.evaluate(tmp_path / "bev", "sift", tmp_path / "res2", **kw)["sift"]
    assert second["pairs_reused_from_cache"] == first["n_pairs"]
    for k in ("maa_rot", "maa_trans", "maa_both", "per_bin", "mean_matches"):
        assert second[k] == first[k]
    # a line cut short by an interruption is ignored, not fatal
    cache_file = next((tmp_path / "cache").glob("*/pairs.jsonl"))
    with open(cache_file, "a") as f:
        f.write('{"key": "abc", "rec')
    assert len(bev.PairCache(cache_file.parent, {}).records) == first["n_pairs"]


def test_records_do_not_depend_on_the_number_of_workers(tmp_path):
    """Pairs scored in parallel threads give the records of a one-thread run, in pair order."""
    _build_one_per_bin(tmp_path)
    kw = dict(max_keypoints=512, matcher=_matcher(), progress=False, plot=False)
    one = bev.evaluate(tmp_path / "bev", "sift", tmp_path / "res1", workers=1,
                       cache_dir=tmp_path / "cache1", **kw)["sift"]
    three = bev.evaluate(tmp_path / "bev", "sift", tmp_path / "res3", workers=3,
                         cache_dir=tmp_path / "cache3", **kw)["sift"]
    assert three["pairs_reused_from_cache"] == 0
    pairs1 = json.loads((tmp_path / "res1" / "pairs-sift.json").read_text())
    pairs3 = json.loads((tmp_path / "res3" / "pairs-sift.json").read_text())
    assert pairs3 == pairs1 and len(pairs1) == one["n_pairs"] > 3
    def cached(folder):  # the per-pair cache, as written: in pair order
        path = next(folder.glob("*/pairs.jsonl"))
        return [json.loads(line) for line in path.read_text().splitlines()]
    assert cached(tmp_path / "cache3") == cached(tmp_path / "cache1")
    with pytest.raises(UserError, match="workers"):
        bev.evaluate(tmp_path / "bev", "sift", tmp_path / "res0", workers=0, **kw)


def test_rescore_from_cached_features_reproduces_the_records(tmp_path):
    """pipelines/bev_rescore.py: records scored again from the cached features alone equal
    the cached ones, and a changed cached record is reported."""
    from conftest import load_pipeline

    _build_one_per_bin(tmp_path)
    bev.evaluate(tmp_path / "bev", "sift", tmp_path / "res", max_keypoints=512, progress=False,
                 plot=False, cache_dir=tmp_path / "cache")
    rescore = load_pipeline("bev_rescore").rescore
    n, diffs = rescore(tmp_path / "bev", tmp_path / "cache", "sift", every=2, workers=2,
                       max_keypoints=512)
    total = len(bev.load_bev(tmp_path / "bev")["pairs"])
    assert total >= 3 and n == (total + 1) // 2 and diffs == []
    path = next((tmp_path / "cache").glob("*/pairs.jsonl"))
    lines = path.read_text().splitlines()
    first = json.loads(lines[0])
    first["record"]["n_inliers"] += 1
    path.write_text("\n".join([json.dumps(first)] + lines[1:]) + "\n")
    n, diffs = rescore(tmp_path / "bev", tmp_path / "cache", "sift", every=2, workers=2,
                       max_keypoints=512)
    assert len(diffs) == 1 and first["key"] in diffs[0]


def test_concurrent_evaluations_into_one_folder_keep_both(tmp_path, monkeypatch):
    """A method that another bev-eval wrote into results.json meanwhile is not overwritten."""
    _build_one_per_bin(tmp_path)
    kw = dict(max_keypoints=512, matcher=_matcher(), progress=False, plot=False,
              cache_dir=tmp_path / "cache", max_pairs=2)
    results_file = tmp_path / "res" / "results.json"
    digest = hashlib.sha1((tmp_path / "bev" / "bev.json").read_bytes()).hexdigest()[:12]
    summarize = bev.summarize

    def other_run_finishes_meanwhile(*a, **k):
        done = json.loads(results_file.read_text()) if results_file.is_file() else {}
        done["other"] = {**done.get("sift", {}), "bev_sha1": digest}
        results_file.write_text(json.dumps(done))
        return summarize(*a, **k)

    # the package re-exports the function; evaluate() calls the one of its own module
    monkeypatch.setattr(importlib.import_module("drkf_sfm.bench.bev.evaluate"), "summarize",
                        other_run_finishes_meanwhile)
    bev.evaluate(tmp_path / "bev", "sift", tmp_path / "res", **kw)
    saved = json.loads(results_file.read_text())
    assert set(saved) == {"sift", "other"}
    assert not list((tmp_path / "res").glob("*.tmp"))


def test_feature_cache_keys_on_picture_content(tmp_path):
    calls = []

    def extractor(img):
        calls.append(img.mean())
        return {"keypoints": np.zeros((1, 2)), "descriptors": np.ones((1, 4))}

    for value in (10, 200):  # same name, other picture (another survey)
        root = tmp_path / f"survey{value}"
        root.mkdir()
        cv2.imwrite(str(root / "a.png"), np.full((8, 8), value, np.uint8))
        bev.FeatureCache(extractor, tmp_path / "cache", root)("a", "a.png")
        bev.FeatureCache(extractor, tmp_path / "cache", root)("a", "a.png")  # from disk
    assert calls == [10.0, 200.0]
    assert not list((tmp_path / "cache").glob("*.tmp*"))  # written atomically


def test_cli_registers_commands(tmp_path):
    from drkf_sfm.cli import build_parser, main

    args = build_parser().parse_args(["bev-build", "imgs", "--output", "o", "--synthetic-roll",
                                      "--bin-deg", "15"])
    assert args.synthetic_roll and args.bin_deg == 15 and callable(args.func)
    args = build_parser().parse_args(["bev-eval", "b", "--features", "sift,orb", "--output", "r"])
    assert args.features == "sift,orb" and callable(args.func)
    assert main(["bev-eval", str(tmp_path / "nothing"), "--output", str(tmp_path / "r")]) == 2
    assert main(["bev-build", str(tmp_path / "none"), "--output", str(tmp_path / "o")]) == 2


from conftest import CALITERRA, add_tracks  # noqa: E402  (../shared beside the repository)


@pytest.mark.slow
@pytest.mark.skipif(not CALITERRA.is_dir(), reason="caliterra survey not available")
def test_end_to_end_on_caliterra_subset(tmp_path):
    """Real SfM (sift, reduced size) on 8 photos of two strips, build with roll, evaluate (~30 s)."""
    pytest.importorskip("drkf_sfm.matching.match")
    images = tmp_path / "images"
    images.mkdir()
    # two strips flown in opposite directions
    for i in (9366, 9367, 9368, 9369, 9376, 9377, 9378, 9379):
        (images / f"IMG_{i}.jpg").symlink_to(CALITERRA / f"IMG_{i}.jpg")
    opts = bev.BuildOptions(pairs_per_bin=2, bin_deg=45, synthetic_roll=True, max_keypoints=2048,
                            resize_max=800)
    data = bev.build(images, tmp_path / "bev", opts)
    meta = data["meta"]
    assert meta["num_registered_images"] >= 6
    assert meta["origin"]["lat"] == pytest.approx(30.17, abs=0.01)
    assert meta["counts_per_bin"] == {bev.bin_label(k, 45): 2 for k in range(8)}
    for name, e in data["images"].items():
        assert (tmp_path / "bev" / e["file"]).is_file() and (tmp_path / "bev" / e["depth"]).is_file()
        assert (bev.load_depth(tmp_path / "bev" / e["depth"]) > 0).sum() > 50
    res = bev.evaluate(tmp_path / "bev", "sift", tmp_path / "res", max_keypoints=1024, max_pairs=6,
                       progress=False, num_pictures=1)
    assert res["sift"]["n_pairs"] == 6 and res["sift"]["maa_rot"] > 0.3


def test_build_passes_camera_model_and_overwrite_to_the_reconstruction(tmp_path):
    images, fake = _fake_survey(tmp_path)
    seen = []

    def recording(image_dir, output_dir, **kwargs):
        seen.append(kwargs)
        return fake(image_dir, output_dir, **kwargs)

    opts = bev.BuildOptions(min_dist=10, max_dist=30, bin_deg=30, pairs_per_bin=1,
                            min_covisible=20, camera_model="SIMPLE_RADIAL")
    bev.build(images, tmp_path / "bev", opts, reconstruct=recording, plot=False)
    bev.build(images, tmp_path / "bev", bev.BuildOptions(min_dist=10, max_dist=30, bin_deg=30,
              pairs_per_bin=1, min_covisible=20), reconstruct=recording, plot=False,
              overwrite_sfm=True)
    assert [(k["camera_model"], k["overwrite"]) for k in seen] == \
        [("SIMPLE_RADIAL", False), ("OPENCV", True)]
    assert json.loads((tmp_path / "bev" / "bev.json").read_text())["meta"]["options"][
        "camera_model"] == "OPENCV"
