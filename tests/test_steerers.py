"""Steerers: fitting, files, and the steered matcher (synthetic exact steering, real quarter
turns, the matching stage's per-pair power in matches.h5)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drkf_sfm.errors import UserError
from drkf_sfm.features import extract, h5io
from drkf_sfm.features.images import read_image
from drkf_sfm.matching import confs, match
from drkf_sfm.matching.matchers.steered import SteeredMutualNN
from drkf_sfm.steerers import Steerer, load, shipped
from drkf_sfm.steerers.fit import cosines, describe_turns, fit, fit_matrices, turned

torch.set_num_threads(1)
from conftest import CALITERRA  # noqa: E402

needs_data = pytest.mark.skipif(not CALITERRA.is_dir(), reason="caliterra images not available")


def shipped_order() -> int:
    from drkf_sfm.steerers import resolve

    return resolve("aliked-n16rot").order


def _rotation_steerer(d: int = 8, seed: int = 0) -> Steerer:
    """An exact C4 steerer: S a random orthogonal map with S^4 = I (2-D blocks turned 90 deg)."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(d, d)))
    j = np.kron(np.eye(d // 2), np.array([[0.0, -1.0], [1.0, 0.0]]))
    s = q @ j @ q.T
    return Steerer(np.stack([np.linalg.matrix_power(s, k) for k in range(4)]).astype(np.float32), "test")


def _unit(n: int, d: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, d, generator=g), dim=1)


@pytest.mark.parametrize("mode", ["max-matches", "subset", "max-sim"])
@pytest.mark.parametrize("power", [0, 1, 2, 3])
def test_an_exactly_steered_copy_matches_perfectly_at_its_power(mode, power, tmp_path):
    steerer = _rotation_steerer(16)
    path = steerer.save(tmp_path / "s.npz")
    d0 = _unit(300, 16, 1)
    perm = torch.randperm(300, generator=torch.Generator().manual_seed(2))
    d1 = steerer.steer(d0, power)[perm]  # image 1 = image 0 turned `power` quarter turns
    matcher = SteeredMutualNN({"steerer": str(path), "mode": mode, "subset": 64})
    out = matcher.match(matcher.prepare({"descriptors": d0}), matcher.prepare({"descriptors": d1}))
    m0 = out[0]
    want = torch.empty(300, dtype=torch.int64)
    want[perm] = torch.arange(300)
    assert torch.equal(m0, want)
    if mode != "max-sim":
        assert out[2] == {"steer_power": power}
    assert out[1].min() > 0.999


def test_procrustes_recovers_an_exact_steerer_and_powers_fit_one_matrix():
    steerer = _rotation_steerer(8, seed=3)
    base = _unit(400, 8, 4).numpy()
    views = np.stack([base @ steerer.matrices[k].T for k in range(4)], 1)
    for shape in ("separate", "powers"):
        mats = fit_matrices(views, "procrustes", shape)
        np.testing.assert_allclose(mats, steerer.matrices, atol=1e-4)
    assert min(cosines(views, steerer.matrices)) > 0.9999
    s, report = fit([views[:200], views[200:]], "test", holdout=0.5)
    assert min(report["cosine_steered"]) > 0.9999 and report["points_held_out"] == 200


def test_steerer_file_round_trip(tmp_path):
    steerer = _rotation_steerer(8)
    steerer.card["fit"] = {"cosine_steered": [0.8, 0.9, 0.8]}
    again = load(steerer.save(tmp_path / "x.npz"))
    np.testing.assert_array_equal(again.matrices, steerer.matrices)
    assert again.features == "test" and again.card["fit"]["cosine_steered"] == [0.8, 0.9, 0.8]
    with pytest.raises(UserError):
        load(tmp_path / "missing.npz")


def test_steered_matcher_user_errors():
    with pytest.raises(UserError, match="mode"):
        SteeredMutualNN({"mode": "best"})
    with pytest.raises(UserError, match="auto"):
        SteeredMutualNN({}).match({"descriptors": _unit(3, 8, 0)}, {"descriptors": _unit(3, 8, 1)})
    with pytest.raises(UserError, match="no shipped steerer"):
        SteeredMutualNN({}).bind_features("orb")


@needs_data
def test_a_real_photo_and_its_quarter_turns_recover_the_power():
    from drkf_sfm.features.extractors import get_extractor

    assert "aliked-n16rot" in shipped()
    gray = extract.resize_image(read_image(CALITERRA / "IMG_9370.jpg"), 400)
    ex = get_extractor("aliked-n16rot", max_keypoints=512, device="cpu")
    matcher = SteeredMutualNN({"steerer": "aliked-n16rot"})
    per_quarter = matcher.steerer.order // 4  # powers are steps of 360 / order degrees
    f0 = matcher.prepare({"descriptors": torch.from_numpy(ex(gray)["descriptors"])})
    for k in range(4):
        f1 = matcher.prepare({"descriptors": torch.from_numpy(ex(np.ascontiguousarray(np.rot90(gray, k)))["descriptors"])})
        m0, _, info = matcher.match(f0, f1)
        assert info["steer_power"] == k * per_quarter
        assert (m0 >= 0).sum() > 150


@needs_data
def test_the_turns_are_described_at_the_same_physical_points():
    """describe_turns on an extractor without ``describe`` (re-detection) and with one agree
    for a rotation-invariant descriptor: SIFT's own keypoints, SIFT's descriptors."""
    from drkf_sfm.features.extractors import get_extractor

    gray = extract.resize_image(read_image(CALITERRA / "IMG_9370.jpg"), 320)
    views = describe_turns(get_extractor("sift", max_keypoints=300), gray, 300)
    assert len(views) > 100
    assert min(cosines(views, None)) > 0.8  # SIFT is invariant: unsteered already agrees


@needs_data
def test_matching_stage_records_the_power_per_pair(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    import cv2

    img = cv2.imread(str(CALITERRA / "IMG_9370.jpg"))
    img = cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(images / "a.png"), img)
    cv2.imwrite(str(images / "b.png"), np.ascontiguousarray(np.rot90(img, 3)))
    feats = extract.main({"output": "f", "model": {"name": "aliked-n16rot", "max_keypoints": 256},
                          "preprocessing": {"grayscale": True, "resize_max": None}},
                         images, tmp_path / "f.h5")
    (tmp_path / "pairs.txt").write_text("a.png b.png\n")
    out = match.main("mutual-nn-steered", tmp_path / "pairs.txt", feats, tmp_path / "m.h5")
    with h5io.open_input(out) as f:
        key, _ = h5io.find_pair(f, "a.png", "b.png")
        assert int(f[key].attrs["steer_power"]) == 3 * shipped_order() // 4
    recorded = h5io.read_conf(out)
    assert recorded["steerer"] == "aliked-n16rot" and recorded["version"]
    assert confs.make_conf("mutual-nn-steered-subset")["output"].endswith("-subset1024")


def test_a_quarter_turn_on_the_canvas_is_the_exact_rot90():
    """The odd steps of a C8 steerer use the benchmark's canvas rotation; at 90 degrees it must
    agree with np.rot90 and rot90_points, the exact quarter turns."""
    from drkf_sfm.features.rotation import rotate_image

    rng = np.random.default_rng(0)
    gray = rng.integers(0, 255, (30, 44), dtype=np.uint8)
    kp = rng.uniform(0, 29, (20, 2)).astype(np.float32)
    exact, pts = turned(gray, kp, 1, 4)
    canvas, R = rotate_image(gray, 90.0)
    np.testing.assert_array_equal(canvas, exact)
    np.testing.assert_allclose(kp @ R[:2, :2].T + R[:2, 2], pts, atol=1e-4)
    img45, pts45 = turned(gray, kp, 1, 8)
    assert img45.shape[0] > 30 and img45.shape[1] > 44
    assert (pts45 >= 0).all() and (pts45[:, 0] < img45.shape[1]).all()


def test_an_order_8_steerer_matches_at_every_45_degree_power(tmp_path):
    rng = np.random.default_rng(5)
    q, _ = np.linalg.qr(rng.normal(size=(16, 16)))
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    j = np.kron(np.eye(8), np.array([[c, -s], [s, c]]))
    base = q @ j @ q.T  # S^8 = I
    mats = np.stack([np.linalg.matrix_power(base, k) for k in range(8)]).astype(np.float32)
    path = Steerer(mats, "test").save(tmp_path / "c8.npz")
    d0 = _unit(200, 16, 7)
    matcher = SteeredMutualNN({"steerer": str(path)})
    for power in (1, 3, 6):
        d1 = torch.nn.functional.normalize(d0 @ torch.from_numpy(mats[power].T), dim=1)
        m0, _, info = matcher.match(matcher.prepare({"descriptors": d0}), matcher.prepare({"descriptors": d1}))
        assert info == {"steer_power": power} and torch.equal(m0, torch.arange(200))


def test_a_benchmark_method_spec_sets_the_matchers_settings():
    """``FEATURES+CONF@key=value``: the named conf with those settings, bound to the features'
    steerer; a malformed setting is a one-line error."""
    from drkf_sfm.bench.evaluate import default_matcher, method_matcher
    from drkf_sfm.matching.confs import parse_name

    assert parse_name("mutual-nn-steered-subset@ratio=0.9@mode=max-matches") == (
        "mutual-nn-steered-subset", {"ratio": 0.9, "mode": "max-matches"})
    m = method_matcher("aliked-n16rot+mutual-nn-steered-subset@ratio=0.9", default_matcher())
    assert (m.conf["ratio"], m.conf["mode"], m.conf["steerer"]) == (0.9, "subset", "aliked-n16rot")
    assert method_matcher("sift", default_matcher()) is not m
    with pytest.raises(UserError, match="key=value"):
        method_matcher("aliked-n16rot+mutual-nn-steered-subset@0.9", default_matcher())
    # the same form in any conf name (drkf-sfm match --matcher); an explicit setting wins
    assert confs.make_conf("mutual-nn@ratio=0.9") == confs.make_conf("mutual-nn", ratio=0.9)
    assert confs.make_conf("mutual-nn@ratio=0.9", ratio=0.8)["model"]["ratio"] == 0.8


@needs_data
def test_reconstructs_default_features_are_matched_steered_with_the_ratio_test(tmp_path):
    from drkf_sfm.features import confs as feature_confs
    from drkf_sfm.sfm.reconstruct import ReconstructConf

    default = ReconstructConf().resolve_matcher()
    assert default.features == feature_confs.DEFAULT == "drkf-v3-wide"
    assert default.matcher == "mutual-nn-steered-subset@ratio=0.85"
    # features without a measured steered matcher keep plain mutual NN; a named matcher stays
    assert ReconstructConf(features="sift").resolve_matcher().matcher == confs.DEFAULT
    assert ReconstructConf(matcher="mutual-nn-ratio").resolve_matcher().matcher == "mutual-nn-ratio"
    assert confs.for_features(feature_confs.get("aliked-n16rot")) == "mutual-nn-steered-subset"

    import cv2

    images = tmp_path / "images"
    images.mkdir()
    img = cv2.resize(cv2.imread(str(CALITERRA / "IMG_9370.jpg")), (320, 240),
                     interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(images / "a.png"), img)
    cv2.imwrite(str(images / "b.png"), np.ascontiguousarray(np.rot90(img, 1)))
    feats = extract.main(feature_confs.get(default.features, max_keypoints=512, resize_max=None),
                         images, tmp_path / "f.h5")
    (tmp_path / "pairs.txt").write_text("a.png b.png\n")
    name, settings = confs.parse_name(default.matcher)
    out = match.main(confs.make_conf(name, **settings), tmp_path / "pairs.txt", feats,
                     tmp_path / "m.h5")
    from drkf_sfm.steerers import resolve

    order = resolve("drkf-v3").order
    with h5io.open_input(out) as f:
        key, _ = h5io.find_pair(f, "a.png", "b.png")
        assert int(f[key].attrs["steer_power"]) == order // 4
        assert (f[key]["matches0"][()] >= 0).sum() > 50
    assert h5io.read_conf(out)["ratio"] == 0.85
