"""Mutual NN matching, pair strategies (real EXIF GPS), the matching stage and its CLIs."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

from drkf_sfm import cli
from drkf_sfm.errors import UserError
from drkf_sfm.features import extract, h5io
from drkf_sfm.features.images import read_image
from drkf_sfm.matching import confs, match, pairs
from drkf_sfm.matching.matchers.mutual_nn import MutualNN

torch.set_num_threads(1)
from conftest import CALITERRA  # noqa: E402  (../shared beside the repository)
from mutual_nn_reference import reference_mutual_nn  # noqa: E402
needs_data = pytest.mark.skipif(not CALITERRA.is_dir(), reason="caliterra images not available")
FIRST10 = [f"IMG_{i}.jpg" for i in range(9354, 9364)]


def _unit(n: int, d: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, d, generator=g), dim=1)


# ---------------------------------------------------------------- mutual_nn

def test_mutual_nn_recovers_a_permutation():
    desc0 = _unit(300, 64)
    perm = torch.randperm(300, generator=torch.Generator().manual_seed(1))
    noise = 0.01 * _unit(300, 64, seed=2)
    desc1 = torch.nn.functional.normalize(desc0[perm] + noise, dim=1)
    m0, s0 = match.mutual_nn(desc0, desc1)
    assert m0.dtype == torch.int64 and s0.dtype == torch.float32 and m0.shape == (300,)
    inverse = torch.argsort(perm)  # desc1[inverse[i]] is desc0[i]
    assert torch.equal(m0, inverse)
    assert (s0 > 0.99).all() and (s0 <= 1).all()
    # Chunked rows give the same answer.
    m0c, s0c = match.mutual_nn(desc0, desc1, chunk=7)
    assert torch.equal(m0c, m0) and torch.allclose(s0c, s0)
    # Distractors in desc1 that are far from everything change nothing.
    m0d, _ = match.mutual_nn(desc0, torch.cat([desc1, -desc0[:50]]))
    assert torch.equal(m0d, inverse)


def test_mutual_nn_only_keeps_mutual_matches():
    desc0 = torch.tensor([[1.0, 0.0], [0.9, math.sqrt(1 - 0.81)]])
    desc1 = torch.tensor([[1.0, 0.0]])
    m0, s0 = match.mutual_nn(desc0, desc1)
    assert m0.tolist() == [0, -1] and s0[1] == 0  # both want column 0; only row 0 is mutual


def test_ratio_and_distance_thresholds():
    e = torch.eye(4)
    # row 0 has two almost equal candidates (ambiguous); row 1 has one clear match.
    desc0 = torch.nn.functional.normalize(torch.stack([e[0], e[2]]), dim=1)
    desc1 = torch.nn.functional.normalize(torch.stack([e[0] + 0.30 * e[1], e[0] - 0.32 * e[1],
                                                       e[2] + 0.05 * e[3]]), dim=1)
    m0, _ = match.mutual_nn(desc0, desc1)
    assert m0.tolist() == [0, 2]
    m0, s0 = match.mutual_nn(desc0, desc1, ratio=0.8)
    assert m0.tolist() == [-1, 2] and s0[0] == 0
    d_far = float(torch.dist(desc0[0], desc1[0]))  # ~0.29
    d_near = float(torch.dist(desc0[1], desc1[2]))  # ~0.05
    m0, _ = match.mutual_nn(desc0, desc1, max_distance=(d_far + d_near) / 2)
    assert m0.tolist() == [-1, 2]
    m0, _ = match.mutual_nn(desc0, desc1, max_distance=d_far + 1e-3)
    assert m0.tolist() == [0, 2]
    s = match.mutual_nn(desc0, desc1)[1]
    assert s[1] == pytest.approx(1 - d_near ** 2 / 4, abs=1e-5)


def test_mutual_nn_empty_and_single():
    m0, s0 = match.mutual_nn(torch.zeros(0, 8), _unit(5, 8))
    assert m0.shape == (0,) and s0.shape == (0,)
    m0, _ = match.mutual_nn(_unit(3, 8), torch.zeros(0, 8))
    assert m0.tolist() == [-1, -1, -1]
    d = _unit(3, 8)
    m0, _ = match.mutual_nn(d, d[1:2], ratio=0.5)  # one candidate: the ratio test passes
    assert m0.tolist() == [-1, 0, -1]


# ---------------------------------------------------------------- pairs

def test_exhaustive_and_sequential_counts():
    names = [f"{i:03d}.jpg" for i in range(12)]
    ex = pairs.exhaustive(names)
    assert len(ex) == 66 == len(set(ex)) and all(a < b for a, b in ex)
    seq = pairs.sequential(names, overlap=3)
    assert len(seq) == 3 * 9 + 2 + 1 and ("000.jpg", "003.jpg") in seq and ("000.jpg", "004.jpg") not in seq
    assert len(pairs.sequential(names, overlap=50)) == 66
    with pytest.raises(UserError):
        pairs.sequential(names, overlap=0)


def test_pairs_file_round_trip(tmp_path):
    ps = [("a/1.jpg", "b.jpg"), ("c.jpg", "a/1.jpg")]
    path = pairs.write_pairs(ps, tmp_path / "sub" / "pairs.txt")
    assert path.read_text() == "a/1.jpg b.jpg\nc.jpg a/1.jpg\n"
    assert pairs.read_pairs(path) == ps
    (tmp_path / "p2.txt").write_text("# comment\n\na.jpg   b.jpg 0.93\n")
    assert pairs.read_pairs(tmp_path / "p2.txt") == [("a.jpg", "b.jpg")]
    (tmp_path / "bad.txt").write_text("a.jpg b.jpg\nlonely.jpg\n")
    with pytest.raises(UserError, match="bad.txt:2"):
        pairs.read_pairs(tmp_path / "bad.txt")
    with pytest.raises(UserError, match="whitespace"):
        pairs.write_pairs([("a b.jpg", "c.jpg")], tmp_path / "x.txt")


def _reference_neighbors(gps: dict, names: list[str], k: int, use_altitude: bool = False
                         ) -> set[tuple[str, str]]:
    """k nearest by a local tangent-plane approximation (independent of the ECEF code)."""
    lat0 = math.radians(np.mean([gps[n][0] for n in names]))
    xyz = np.array([[math.radians(gps[n][1]) * 6378137.0 * math.cos(lat0),
                     math.radians(gps[n][0]) * 6378137.0, gps[n][2] if use_altitude else 0.0]
                    for n in names])
    out = set()
    for i in range(len(names)):
        d = np.linalg.norm(xyz - xyz[i], axis=1)
        d[i] = np.inf
        for j in np.argsort(d)[:k]:
            out.add(tuple(sorted((names[i], names[j]))))
    return out


@needs_data
def test_gps_pairs_on_real_exif():
    gps = pairs.read_gps(CALITERRA, FIRST10)
    lat, lon, alt = gps["IMG_9354.jpg"]
    assert lat == pytest.approx(30.17122, abs=1e-4) and lon == pytest.approx(-98.09000, abs=1e-4)
    assert alt == pytest.approx(317.3, abs=0.5)
    assert all(gps[n] is not None for n in FIRST10)
    for k in (1, 2, 4):
        got = pairs.from_gps(CALITERRA, FIRST10, num_neighbors=k, gps=gps)
        assert set(got) == _reference_neighbors(gps, FIRST10, k)
        assert all(FIRST10.index(a) < FIRST10.index(b) for a, b in got)
    # A radius keeps only close pairs: consecutive shots here are ~9-16 m apart.
    near = pairs.from_gps(CALITERRA, FIRST10, num_neighbors=None, radius_m=25.0, gps=gps)
    ref = _reference_neighbors(gps, FIRST10, 9)
    assert set(near) < ref and ("IMG_9354.jpg", "IMG_9355.jpg") in near
    assert ("IMG_9354.jpg", "IMG_9363.jpg") not in near


def test_gps_pairs_ignore_drifting_altitude_by_default():
    """Horizontal neighbours by default; 3-D only when asked (EXIF altitude drifts on drones)."""
    names = [f"{i}.jpg" for i in range(4)]
    # a row of cameras 8-12 m apart whose altitude jumps by 30 m after the second one
    north = [0.0, 10.0, 18.0, 30.0]
    gps = {n: (30.0 + north[i] / 111_000, -98.0, 300.0 + (30.0 if i >= 2 else 0.0))
           for i, n in enumerate(names)}
    flat = set(pairs.from_gps(Path("."), names, num_neighbors=1, gps=gps))
    assert flat == _reference_neighbors(gps, names, 1) and ("1.jpg", "2.jpg") in flat
    tall = set(pairs.from_gps(Path("."), names, num_neighbors=1, gps=gps, use_altitude=True))
    assert tall == _reference_neighbors(gps, names, 1, use_altitude=True)
    assert ("1.jpg", "2.jpg") not in tall


@needs_data
def test_read_gps_agrees_with_pycolmap_import(tmp_path):
    """The pose priors pycolmap's import_images writes carry the same positions."""
    import pycolmap

    names = FIRST10[:3]
    img = tmp_path / "imgs"
    img.mkdir()
    for n in names:
        (img / n).symlink_to(CALITERRA / n)
    db = tmp_path / "db.db"
    pycolmap.Database.open(str(db)).close()
    pycolmap.import_images(str(db), str(img), camera_mode=pycolmap.CameraMode.SINGLE)
    with pycolmap.Database.open(str(db)) as d:
        by_id = {im.image_id: im.name for im in d.read_all_images()}
        priors = {by_id[p.corr_data_id.id]: np.asarray(p.position) for p in d.read_all_pose_priors()}
    ours = pairs.read_gps(img, names)
    for n in names:
        np.testing.assert_allclose(ours[n], priors[n], atol=1e-6)


def test_gps_fallbacks(caplog):
    names = [f"{i}.jpg" for i in range(6)]
    base = (30.0, -98.0, 300.0)
    gps = {n: (base[0] + i * 1e-4, base[1], base[2]) for i, n in enumerate(names)}
    gps["5.jpg"] = None
    with caplog.at_level(logging.WARNING):
        got = pairs.from_gps(Path("."), names, num_neighbors=1, gps=gps)
    assert "1 of 6 images have no GPS" in caplog.text
    # the GPS ones pair with their neighbour; 5.jpg (no GPS) pairs with everything (small set)
    assert {("0.jpg", "1.jpg"), ("1.jpg", "2.jpg"), ("3.jpg", "4.jpg")} <= set(got)
    assert {(n, "5.jpg") for n in names[:5]} <= set(got)
    assert ("0.jpg", "3.jpg") not in got
    none = {n: None for n in names}
    assert pairs.from_gps(Path("."), names, gps=none) == pairs.exhaustive(names)
    many = [f"{i:03d}.jpg" for i in range(101)]
    assert pairs.from_gps(Path("."), many, gps={}, overlap=4) == pairs.sequential(many, 4)


@needs_data
def test_pairs_main_and_cli(tmp_path, capsys):
    img = tmp_path / "imgs"
    img.mkdir()
    for n in FIRST10[:5]:
        (img / n).symlink_to(CALITERRA / n)
    out = pairs.main(img, tmp_path / "p.txt", strategy="gps", num_neighbors=2)
    assert set(pairs.read_pairs(out)) == _reference_neighbors(pairs.read_gps(img, FIRST10[:5]),
                                                              FIRST10[:5], 2)
    assert cli.main(["pairs", str(img), "--output", str(tmp_path / "e.txt"),
                     "--strategy", "exhaustive"]) == 0
    assert len(pairs.read_pairs(tmp_path / "e.txt")) == 10
    assert cli.main(["pairs", str(img), "-o", str(tmp_path / "s.txt"), "--strategy", "sequential",
                     "--overlap", "2"]) == 0
    assert len(pairs.read_pairs(tmp_path / "s.txt")) == 7


# ---------------------------------------------------------------- the matching stage

@pytest.fixture
def features(tmp_path) -> tuple[Path, list[str]]:
    img = tmp_path / "imgs"
    img.mkdir()
    names = ["IMG_9354.png", "IMG_9355.png", "IMG_9356.png"]
    for n in names:
        small = cv2.resize(read_image(CALITERRA / n.replace(".png", ".jpg")), (320, 240),
                           interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(img / n), small)
    return extract.main("sift", img, tmp_path / "f.h5", resize_max=320, max_keypoints=300), names


@needs_data
def test_match_main_layout_resume(features, tmp_path, monkeypatch, caplog):
    feature_path, names = features
    pairs_path = pairs.write_pairs([(names[0], names[1]), (names[1], names[0]), (names[1], names[2]),
                                    (names[0], "gone.png"), (names[2], names[2])], tmp_path / "p.txt")
    calls = []
    real = MutualNN.match
    monkeypatch.setattr(MutualNN, "match", lambda self, *a: calls.append(1) or real(self, *a))
    out = tmp_path / "m.h5"
    conf = {"model": {"name": "mutual-nn", "ratio": 0.9}}
    with caplog.at_level(logging.WARNING):
        assert match.main(conf, pairs_path, feature_path, out) == out
    assert len(calls) == 2  # reversed duplicate, self pair and the pair without features dropped
    assert "gone.png" in caplog.text
    n0 = len(h5io.read_features(feature_path, names[0])["keypoints"])
    with h5py.File(out) as f:
        g = f[h5io.names_to_pair(names[0], names[1])]
        assert g["matches0"].dtype == np.int32 and g["matches0"].shape == (n0,)
        assert g["matching_scores0"].dtype == np.float32 and g["matching_scores0"].shape == (n0,)
        assert json_conf(f)["features"]["output"] == "feats-sift-n300-r320"
        assert json_conf(f)["output"] == "matches-mutual-nn-r0.9_feats-sift-n300-r320"
    m, s = h5io.read_matches(out, names[1], names[0])
    assert len(m) > 30 and (s > 0).all()
    # Independent check: the stored matches are the original algorithm's on the stored descriptors.
    d0 = torch.from_numpy(h5io.read_features(feature_path, names[0])["descriptors"].T.copy())
    d1 = torch.from_numpy(h5io.read_features(feature_path, names[1])["descriptors"].T.copy())
    ref, _ = reference_mutual_nn(d0, d1, ratio=0.9)
    np.testing.assert_array_equal(m[:, ::-1], np.stack([np.flatnonzero(ref >= 0),
                                                        ref[ref >= 0].numpy()], -1))

    # Resume: nothing left to match; then a pairs file listing one new pair (reversed order
    # of a stored one plus a new one) matches only the new one. The conf by name is the same.
    calls.clear()
    match.main("mutual-nn-ratio", pairs_path, feature_path, out)
    assert calls == []
    pairs.write_pairs([(names[1], names[0]), (names[2], names[0])], pairs_path)
    match.main(conf, pairs_path, feature_path, out)
    assert len(calls) == 1
    with pytest.raises(UserError, match="matches-mutual-nn-r0.9"):
        match.main(confs.make_conf(ratio=0.8), pairs_path, feature_path, out)
    # The old call order still works (deprecated) and writes what the new one does.
    with pytest.warns(DeprecationWarning):
        match.main(feature_path, pairs_path, tmp_path / "old.h5", ratio=0.9)
    match.main(conf, pairs_path, feature_path, tmp_path / "new.h5")
    assert _datasets(tmp_path / "old.h5") == _datasets(tmp_path / "new.h5")


def _datasets(path: Path) -> dict[str, bytes]:
    with h5py.File(path, "r") as f:
        out = {}
        f.visititems(lambda k, v: out.__setitem__(k, v[()].tobytes())
                     if isinstance(v, h5py.Dataset) else None)
        return out


def json_conf(f: h5py.File) -> dict:
    import json

    return json.loads(f.attrs["drkf_conf"])


def _cli_error(capsys, argv) -> str:
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"drkf-sfm {argv[0]}: error: "), err
    return lines[0]


def test_cli_pairs_and_match_errors(tmp_path, capsys):
    assert "does not exist" in _cli_error(capsys, ["pairs", str(tmp_path / "nope"), "-o",
                                                   str(tmp_path / "p.txt")])
    (tmp_path / "empty").mkdir()
    assert "no images" in _cli_error(capsys, ["pairs", str(tmp_path / "empty"), "-o",
                                              str(tmp_path / "p.txt")])
    (tmp_path / "empty" / "a.jpg").write_bytes(b"x")
    (tmp_path / "afile").write_text("x")
    line = _cli_error(capsys, ["pairs", str(tmp_path / "empty"), "-o",
                               str(tmp_path / "afile" / "p.txt"), "--strategy", "exhaustive"])
    assert "p.txt" in line
    line = _cli_error(capsys, ["match", "--features", str(tmp_path / "f.h5"), "--pairs",
                               str(tmp_path / "p.txt"), "-o", str(tmp_path / "m.h5")])
    assert "features file" in line and "does not exist" in line
    with h5io.open_output(tmp_path / "f.h5", "features", "{}"):
        pass
    line = _cli_error(capsys, ["match", "--features", str(tmp_path / "f.h5"), "--pairs",
                               str(tmp_path / "p.txt"), "-o", str(tmp_path / "m.h5")])
    assert "pairs file" in line
    (tmp_path / "p.txt").write_text("a.jpg b.jpg\n")
    line = _cli_error(capsys, ["match", "--features", str(tmp_path / "f.h5"), "--pairs",
                               str(tmp_path / "p.txt"), "-o", str(tmp_path / "afile" / "m.h5")])
    assert "m.h5" in line
    line = _cli_error(capsys, ["match", "--features", str(tmp_path / "f.h5"), "--pairs",
                               str(tmp_path / "p.txt"), "-o", str(tmp_path / "m.h5"),
                               "--ratio", "1.5"])
    assert "--ratio" in line
