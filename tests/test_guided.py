"""Guided matching: ground-footprint overlap of two photos, and homography-guided descriptor
matching on a real drone photo warped by a known homography."""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest
import torch

from drkf_sfm.matching.guided import footprint_overlap, footprint_radius, guided_match

torch.set_num_threads(1)
from conftest import SHARED  # noqa: E402  (../shared beside the repository)

LEWIS = SHARED / "datasets" / "lewis" / "images"
needs_data = pytest.mark.skipif(not LEWIS.is_dir(), reason="lewis images not available")
TOL_PX = 3.0  # a match is correct when the true H puts it this close


# ---------------------------------------------------------------- footprint

def _grid_overlap(ca, cb, ra, rb, n=2000) -> float:
    """Numeric reference: the fraction of a fine grid over the smaller circle inside both."""
    (cs, rs), (cl, rl) = sorted([(np.asarray(ca, float), ra), (np.asarray(cb, float), rb)],
                                key=lambda t: t[1])
    u = (np.arange(n) + 0.5) / n * 2 - 1
    x, y = np.meshgrid(cs[0] + rs * u, cs[1] + rs * u)
    small = (x - cs[0]) ** 2 + (y - cs[1]) ** 2 <= rs * rs
    both = small & ((x - cl[0]) ** 2 + (y - cl[1]) ** 2 <= rl * rl)
    return both.sum() / small.sum()


def test_footprint_radius_uses_half_the_short_side_fov():
    # 100 m up, f = 1000 px, short side 3000 px: tan(half fov) = 1.5
    assert footprint_radius(100.0, 1000.0, 3000.0) == pytest.approx(150.0)
    assert footprint_radius(0.0, 1000.0, 3000.0) == 0.0
    with pytest.raises(ValueError):
        footprint_radius(100.0, 0.0, 3000.0)


def test_footprint_overlap_special_cases():
    assert footprint_overlap((5, -3), (5, -3), 40, 40) == pytest.approx(1.0)
    assert footprint_overlap((0, 0), (100, 0), 30, 40) == 0.0
    assert footprint_overlap((0, 0), (70, 0), 30, 40) == 0.0       # tangent from outside
    assert footprint_overlap((0, 0), (10, 5), 10, 50) == 1.0        # small inside the large
    assert footprint_overlap((10, 5), (0, 0), 50, 10) == 1.0
    with pytest.raises(ValueError):
        footprint_overlap((0, 0), (1, 1), 0, 10)
    with pytest.raises(ValueError):
        footprint_overlap((0, 0, 0), (1, 1), 5, 10)


@pytest.mark.parametrize("ca, cb, ra, rb", [
    ((0, 0), (10, 0), 20, 20),     # offset by half a diameter
    ((0, 0), (0, 20), 20, 20),     # offset by a radius: the classic lens
    ((3, 4), (30, -7), 15, 25),    # unequal radii, partial
    ((0, 0), (18, 0), 5, 20),      # small circle straddling the large one's edge
])
def test_footprint_overlap_matches_a_grid_estimate_and_is_symmetric(ca, cb, ra, rb):
    got = footprint_overlap(ca, cb, ra, rb)
    assert 0.0 < got < 1.0
    assert got == pytest.approx(_grid_overlap(ca, cb, ra, rb), abs=1e-2)
    assert footprint_overlap(cb, ca, rb, ra) == pytest.approx(got, abs=1e-12)
    if (ca, cb, ra, rb) == ((0, 0), (0, 20), 20, 20):
        # lens of two unit circles one radius apart: 2*pi/3 - sqrt(3)/2, over pi
        assert got == pytest.approx((2 * math.pi / 3 - math.sqrt(3) / 2) / math.pi, abs=1e-12)


# ---------------------------------------------------------------- guided_match (synthetic)

def test_guided_match_radius_behind_camera_and_lone_candidates():
    desc = torch.nn.functional.normalize(torch.randn(4, 16, generator=torch.Generator()
                                                     .manual_seed(0)), dim=1)
    k0 = np.array([[10.0, 10.0], [50.0, 50.0], [90.0, 10.0], [10.0, 90.0]])
    # the same descriptors, image 1 shifted by (+5, 0); point 3 moved 20 px away from its spot
    k1 = k0 + [5.0, 0.0]
    k1[3] += [20.0, 0.0]
    H = np.array([[1.0, 0, 5], [0, 1.0, 0], [0, 0, 1]])
    m, s = guided_match(k0, desc, k1, desc, H, radius=8.0)
    assert m.tolist() == [0, 1, 2, -1]
    assert np.allclose(s[:3], 1.0, atol=1e-5) and s[3] == 0.0
    # identity guidance: 5 px off is inside 8 px but outside 4 px
    assert guided_match(k0, desc, k1, desc, np.eye(3), radius=8.0)[0].tolist()[:3] == [0, 1, 2]
    assert (guided_match(k0, desc, k1, desc, np.eye(3), radius=4.0)[0] == -1).all()
    # w = 1 - x / 60 is <= 0 for x >= 60: point 2 (x = 90) projects behind the camera. Its
    # partner sits exactly where dividing by the negative w puts it, so only the w check stops it
    Hb = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1 / 60, 0, 1.0]])
    p = np.c_[k0, np.ones(4)] @ Hb.T
    k1b = p[:, :2] / p[:, 2:]
    assert p[2, 2] < 0 < p[[0, 1, 3], 2].min()
    assert guided_match(k0, desc, k1b, desc, Hb, radius=8.0)[0].tolist() == [0, 1, -1, 3]


def test_guided_match_ratio_test_rejects_ambiguous_neighbours():
    e = torch.eye(32)
    query = torch.nn.functional.normalize(e[0] + 0.1 * e[2], dim=0)[None]
    # image 1 holds two near-identical candidates 2 px apart: distances 0.0996 and 0.1017
    d1 = torch.nn.functional.normalize(torch.stack([e[0], e[0] + 0.02 * e[1]]), dim=1)
    k0 = np.array([[100.0, 100.0]])
    k1 = np.array([[100.0, 100.0], [102.0, 100.0]])
    assert guided_match(k0, query, k1, d1, np.eye(3), ratio=0.95)[0].tolist() == [-1]
    assert guided_match(k0, query, k1, d1, np.eye(3), ratio=1.0)[0].tolist() == [0]
    # far away the twin is no longer a candidate, and the lone one passes
    k1far = np.array([[100.0, 100.0], [130.0, 100.0]])
    m, s = guided_match(k0, query, k1far, d1, np.eye(3), ratio=0.95)
    assert m.tolist() == [0] and s[0] == pytest.approx(1 / math.sqrt(1.01), abs=1e-6)


def _brute_force(k0, d0, k1, d1, H, radius, ratio):
    """The definition, on full matrices: candidates, best / runner-up both ways, mutual."""
    def proj(H, p):
        q = np.c_[p, np.ones(len(p))] @ H.T
        return q[:, :2] / q[:, 2:], q[:, 2] > 0
    f, wf = proj(H, k0)
    b, wb = proj(np.linalg.inv(H), k1)
    cand = ((np.linalg.norm(f[:, None] - k1[None], axis=2) <= radius) & wf[:, None] & wb[None]
            & (np.linalg.norm(b[None] - k0[:, None], axis=2) <= radius))
    S = np.where(cand, d0 @ d1.T, -np.inf)

    def best(S):
        top = -np.sort(-S, axis=1)[:, :2]
        dist = np.sqrt(np.clip(2 - 2 * top, 0, None))
        return S.argmax(1), np.isfinite(top[:, 0]) & (dist[:, 0] < ratio * dist[:, 1])
    j, ok0 = best(S)
    i, ok1 = best(S.T)
    return np.where(ok0 & ok1[j] & (i[j] == np.arange(len(k0))), j, -1)


@pytest.mark.parametrize("seed", range(4))
def test_guided_match_equals_the_brute_force_definition(seed):
    rng = np.random.default_rng(seed)
    n0, n1 = rng.integers(100, 400, 2)
    k0, k1 = rng.uniform(0, 100, (n0, 2)), rng.uniform(0, 100, (n1, 2))
    d0 = rng.normal(size=(n0, 8)).astype(np.float32)
    d1 = rng.normal(size=(n1, 8)).astype(np.float32)
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    # strong perspective: some points of each image land behind the other camera
    H = np.eye(3) + rng.normal(scale=[[0.05, 0.05, 2], [0.05, 0.05, 2], [0.01, 0.01, 0]])
    want = _brute_force(k0, d0, k1, d1, H, 8.0, 0.95)
    assert (want >= 0).sum() > 20
    for chunk in (2048, 37):
        got, _ = guided_match(k0, d0, k1, d1, H, radius=8.0, ratio=0.95, chunk=chunk)
        assert np.array_equal(got, want)


def test_guided_match_rejects_bad_shapes():
    k = np.zeros((5, 2))
    d = np.ones((5, 8)) / math.sqrt(8)
    H = np.eye(3)
    with pytest.raises(ValueError, match="kpts0"):
        guided_match(np.zeros((5, 3)), d, k, d, H)
    with pytest.raises(ValueError, match="desc1"):
        guided_match(k, d, k, np.ones((4, 8)), H)
    with pytest.raises(ValueError, match="descriptor sizes"):
        guided_match(k, d, k, np.ones((5, 16)), H)
    with pytest.raises(ValueError, match="3x3"):
        guided_match(k, d, k, d, np.eye(2))
    with pytest.raises(ValueError, match="singular"):
        guided_match(k, d, k, d, np.zeros((3, 3)))
    m, s = guided_match(np.zeros((0, 2)), np.zeros((0, 8)), k, d, H)
    assert m.shape == (0,) and m.dtype == np.int32 and s.dtype == np.float32


# ---------------------------------------------------------------- guided_match (real photo)

def _rootsift(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    kp, desc = cv2.SIFT_create(nfeatures=2000).detectAndCompute(img, None)
    desc = desc.astype(np.float32)
    desc /= desc.sum(1, keepdims=True) + 1e-12        # RootSIFT: L1, sqrt -> unit L2
    desc = np.sqrt(desc)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    return np.array([k.pt for k in kp], dtype=np.float64), desc


def _apply(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts, np.ones(len(pts))] @ H.T
    return p[:, :2] / p[:, 2:]


def _rotation_about(c, deg: float, scale: float = 1.0) -> np.ndarray:
    return np.vstack([cv2.getRotationMatrix2D((float(c[0]), float(c[1])), deg, scale), [0, 0, 1]])


def _plain_mnn(desc0: np.ndarray, desc1: np.ndarray, ratio: float = 0.8) -> np.ndarray:
    """Baseline: mutual nearest neighbours over the whole image with Lowe's ratio test."""
    dist = np.sqrt(np.clip(2 - 2 * desc0 @ desc1.T, 0, None))
    nn01, nn10 = dist.argmin(1), dist.argmin(0)
    d_sorted = np.sort(dist, axis=1)
    ok = (d_sorted[:, 0] < ratio * d_sorted[:, 1]) & (nn10[nn01] == np.arange(len(desc0)))
    return np.where(ok, nn01, -1)


def _correct(matches0: np.ndarray, k0: np.ndarray, k1: np.ndarray, H: np.ndarray):
    """(number correct under the true H, precision)"""
    i = np.flatnonzero(matches0 >= 0)
    if len(i) == 0:
        return 0, 0.0
    err = np.linalg.norm(_apply(H, k0[i]) - k1[matches0[i]], axis=1)
    n = int((err < TOL_PX).sum())
    return n, n / len(i)


@pytest.fixture(scope="module")
def warped_pair():
    path = sorted(p for p in LEWIS.iterdir() if p.suffix.lower() == ".jpg")[0]
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    s = 800 / max(img.shape)
    img = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)),
                     interpolation=cv2.INTER_AREA)
    h, w = img.shape
    c = np.array([w / 2, h / 2])
    persp = np.array([[1, 0, 0], [0, 1, 0], [2e-4, -1.5e-4, 1]])
    H = _rotation_about(c, 37.0, 0.85) @ np.array([[1, 0, -c[0]], [0, 1, -c[1]], [0, 0, 1]])
    H = np.array([[1, 0, c[0]], [0, 1, c[1]], [0, 0, 1]]) @ persp @ H
    # translate so that the whole warped photo stays in frame
    corners = _apply(H, np.array([[0, 0], [w, 0], [w, h], [0, h]], float))
    lo, hi = corners.min(0), corners.max(0)
    H = np.array([[1, 0, -lo[0]], [0, 1, -lo[1]], [0, 0, 1]]) @ H
    size = tuple(int(v) for v in np.ceil(hi - lo))
    warped = cv2.warpPerspective(img, H, size, flags=cv2.INTER_LINEAR)
    k0, d0 = _rootsift(img)
    k1, d1 = _rootsift(warped)
    return {"k0": k0, "d0": d0, "k1": k1, "d1": d1, "H": H, "c": c, "path": path.name}


@needs_data
def test_guided_match_on_a_real_photo_with_known_homography(warped_pair):
    p = warped_pair
    k0, d0, k1, d1, H = p["k0"], p["d0"], p["k1"], p["d1"], p["H"]
    assert len(k0) > 1000 and len(k1) > 1000

    # the true geometry only has to absorb keypoint localisation noise: a 4 px window
    t0 = time.perf_counter()
    m_true, s_true = guided_match(k0, d0, k1, d1, H, radius=4.0)
    seconds = time.perf_counter() - t0
    n_true, prec_true = _correct(m_true, k0, k1, H)
    n_true8, prec_true8 = _correct(guided_match(k0, d0, k1, d1, H, radius=8.0)[0], k0, k1, H)
    n_plain, prec_plain = _correct(_plain_mnn(d0, d1), k0, k1, H)

    # the homography the pair is predicted to have: 3 px and 0.5 deg off the truth
    H_pert = (np.array([[1, 0, 3.0], [0, 1, 0], [0, 0, 1]])
              @ _rotation_about(_apply(H, p["c"][None])[0], 0.5) @ H)
    m_pert, _ = guided_match(k0, d0, k1, d1, H_pert, radius=8.0)
    n_pert, prec_pert = _correct(m_pert, k0, k1, H)

    m_id, _ = guided_match(k0, d0, k1, d1, np.eye(3), radius=8.0)
    n_id, prec_id = _correct(m_id, k0, k1, H)
    print(f"\n{p['path']}: {len(k0)} / {len(k1)} kpts; correct @{TOL_PX:g}px (precision): "
          f"true H r4 {n_true} ({prec_true:.3f}), true H r8 {n_true8} ({prec_true8:.3f}), "
          f"perturbed H r8 {n_pert} ({prec_pert:.3f}), identity r8 {n_id} ({prec_id:.3f}), "
          f"plain MNN r0.8 {n_plain} ({prec_plain:.3f}); guided_match {seconds:.3f} s")

    # (a) the true geometry: precise, and more correct matches than unguided matching. At 8 px
    # the few wrong ones are lone candidates of low similarity, which no ratio test can reject
    assert prec_true >= 0.95
    assert n_true > n_plain and n_true8 > n_plain
    assert prec_true8 >= 0.90
    # (b) a few pixels of error in the prediction cost little
    assert prec_pert >= 0.90
    assert n_pert >= 0.8 * max(n_true, n_true8)
    # (c) the wrong guidance (identity on a 37 deg rotated pair) finds far fewer
    assert n_id < 0.2 * n_true

    # (d) layout and mutual consistency
    for m, s in [(m_true, s_true)]:
        assert m.shape == (len(k0),) and m.dtype == np.int32
        assert s.shape == (len(k0),) and s.dtype == np.float32
        assert m.min() >= -1 and m.max() < len(k1)
        assert (s[m < 0] == 0).all() and (s[m >= 0] > 0).all() and (s <= 1 + 1e-5).all()
        used = m[m >= 0]
        assert len(np.unique(used)) == len(used)
    # scores are the cosine similarities of the matched descriptors
    i = np.flatnonzero(m_true >= 0)
    assert np.allclose(s_true[i], (d0[i] * d1[m_true[i]]).sum(1), atol=1e-5)


@needs_data
def test_guided_match_is_independent_of_chunking_and_input_type(warped_pair):
    p = warped_pair
    ref = guided_match(p["k0"], p["d0"], p["k1"], p["d1"], p["H"])
    for chunk in (1000, 333):
        m, s = guided_match(torch.from_numpy(p["k0"]), torch.from_numpy(p["d0"]),
                            p["k1"], p["d1"], torch.from_numpy(p["H"]), chunk=chunk)
        assert np.array_equal(m, ref[0])
        assert np.allclose(s, ref[1])
