"""Matcher plug-ins: the fast mutual NN against the original, the registry (entry points),
named confs and what matches.h5 records, and SIGKILL-then-resume of the matching stage."""

from __future__ import annotations

import importlib.metadata
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import MappingProxyType

import cv2
import h5py
import numpy as np
import pytest
import torch

from drkf_sfm import cli
from drkf_sfm.errors import UserError
from drkf_sfm.features import extract, h5io
from drkf_sfm.features.images import read_image
from drkf_sfm.matching import confs, match, matchers, pairs
from drkf_sfm.matching.matchers import BaseMatcher
from drkf_sfm.matching.matchers.mutual_nn import MutualNN, mutual_nn
from drkf_sfm.executor import Executor, ThreadExecutor, local_executor

from conftest import CALITERRA  # noqa: E402  (../shared beside the repository)
from mutual_nn_reference import reference_mutual_nn  # noqa: E402

needs_data = pytest.mark.skipif(not CALITERRA.is_dir(), reason="caliterra images not available")


def _unit(n: int, d: int, g: torch.Generator) -> torch.Tensor:
    return torch.nn.functional.normalize(torch.randn(n, d, generator=g), dim=1)


def _assert_same(desc0, desc1, **kw):
    ref = reference_mutual_nn(desc0, desc1, **kw)
    got = mutual_nn(desc0, desc1, **kw)
    assert torch.equal(got[0], ref[0]), (int((got[0] != ref[0]).sum()), kw)
    assert torch.equal(got[1], ref[1]), kw


SETTINGS = ({}, {"ratio": 0.9}, {"ratio": 0.8, "max_distance": 0.9}, {"chunk": 50},
            {"ratio": 0.95, "chunk": 130})


def test_fast_mutual_nn_equals_the_original_on_random_descriptors():
    g = torch.Generator().manual_seed(0)
    for trial in range(15):
        n, m = (int(x) for x in torch.randint(1, 300, (2,), generator=g))
        a, b = _unit(n, 32, g), _unit(m, 32, g)
        if trial % 3 == 0:   # exact duplicates on both sides: ties in rows and columns
            b = torch.cat([b, b[: m // 2]])
            a = torch.cat([a, a[: n // 3], b[:5]])
        if trial % 4 == 1:   # hloc's float16 files: norms off by ~1e-3, many rounding ties
            a, b = a.half().float(), b.half().float()
        if trial % 5 == 2:   # not unit length at all
            a, b = a * 1.7, b * torch.rand(len(b), 1, generator=g)
        for kw in SETTINGS:
            _assert_same(a, b, **kw)
    # Few columns (no blocks), one row, quantised values (ties everywhere).
    _assert_same(_unit(300, 16, g), _unit(40, 16, g), ratio=0.9)
    _assert_same(_unit(1, 16, g), _unit(200, 16, g))
    q = torch.round(_unit(400, 8, g) * 4) / 4
    _assert_same(q, torch.round(_unit(300, 8, g) * 4) / 4, ratio=0.9)
    # The product's shape the stage sees, with a reused buffer.
    a, b = _unit(2048, 128, g), _unit(1500, 128, g)
    ref = reference_mutual_nn(a, b, ratio=0.95)
    ws: list = []
    for bb in (b, b[:1000], b):
        got = mutual_nn(a, bb, ratio=0.95, workspace=ws)
        if bb is b:
            assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1])


@needs_data
def test_fast_mutual_nn_equals_the_original_on_real_descriptors(tmp_path):
    img = tmp_path / "imgs"
    img.mkdir()
    names = ["IMG_9354.png", "IMG_9355.png"]
    for n in names:
        small = cv2.resize(read_image(CALITERRA / n.replace(".png", ".jpg")), (480, 360),
                           interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(img / n), small)
    for features in ("sift", "drkf"):
        path = extract.main(features, img, tmp_path / f"{features}.h5", resize_max=480,
                            max_keypoints=1024, device="cpu")
        d0, d1 = (torch.from_numpy(h5io.read_features(path, n)["descriptors"].T.copy())
                  for n in names)
        for kw in SETTINGS[:3]:
            _assert_same(d0, d1, **kw)
            _assert_same(d1, d0, **kw)
        assert (reference_mutual_nn(d0, d1)[0] >= 0).sum() > 100


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")
def test_fast_mutual_nn_on_cuda():
    g = torch.Generator().manual_seed(3)
    a, b = _unit(4096, 128, g).cuda(), _unit(4096, 128, g).cuda()
    for kw in SETTINGS[:3]:
        _assert_same(a, b, **kw)


# ---------------------------------------------------------------- registry and confs

class TinyMatcher(BaseMatcher):
    """Keypoint i to keypoint i: a stand-in for a plug-in (e.g. a learned matcher)."""

    default_conf = MappingProxyType({"limit": None})
    required_inputs = ("descriptors", "keypoints")

    def version(self) -> str:
        return "tiny-1"

    def match(self, data0, data1):
        n, m = len(data0["keypoints"]), len(data1["keypoints"])
        m0 = torch.arange(n)
        m0[m0 >= min(m, self.conf["limit"] or m)] = -1
        return m0, (m0 >= 0).float() * 0.5


class NotAMatcher:
    pass


@pytest.fixture
def plugins(monkeypatch):
    """Install entry points in group drkf_sfm.matchers, as ``pip install`` of a plug-in would."""
    real = importlib.metadata.entry_points
    group = matchers.ENTRY_POINT_GROUP
    fake = [importlib.metadata.EntryPoint("tiny", "test_matchers:TinyMatcher", group),
            importlib.metadata.EntryPoint("broken", "no_such_module_xyz:M", group),
            importlib.metadata.EntryPoint("bogus", "test_matchers:NotAMatcher", group),
            importlib.metadata.EntryPoint("mutual-nn", "test_matchers:TinyMatcher", group)]

    def entry_points(**kw):
        return [ep for ep in fake if ep.group == kw["group"]] if kw.get("group") == group \
            else real(**kw)
    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)


def _synthetic_features(path: Path, n_images: int, n_kp: int, seed: int = 0) -> list[str]:
    rng = np.random.default_rng(seed)
    names = [f"d/img{i:02d}.jpg" for i in range(n_images)]
    base = rng.normal(size=(n_kp, 64))
    with h5io.open_output(path, "features", json.dumps({"output": "feats-synthetic"})) as f:
        for name in names:
            d = base + 0.8 * rng.normal(size=base.shape)    # overlapping "views"
            h5io.write_features(f, name, {
                "keypoints": rng.uniform(0, 100, (n_kp, 2)), "scores": rng.uniform(size=n_kp),
                "descriptors": (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)},
                (100, 100))
    return names


def test_plugin_matcher_by_entry_point(plugins, tmp_path, capsys, caplog):
    assert matchers.available_matchers() == ["mutual-nn", "mutual-nn-steered", "bogus", "broken", "tiny"]
    assert "plug-in" in confs.conf_names()["tiny"]
    assert matchers.matcher_class("mutual-nn").__name__ == "MutualNN"  # built-in wins
    assert "ignoring plug-in matcher 'mutual-nn'" in caplog.text
    f = tmp_path / "f.h5"
    names = _synthetic_features(f, 3, 20)
    p = pairs.write_pairs(pairs.exhaustive(names), tmp_path / "p.txt")
    assert cli.main(["match", "--features", str(f), "--pairs", str(p), "-o",
                     str(tmp_path / "m.h5"), "--matcher", "tiny"]) == 0
    m, s = h5io.read_matches(tmp_path / "m.h5", names[1], names[0])
    np.testing.assert_array_equal(m, np.stack([np.arange(20)] * 2, 1))
    assert (s == 0.5).all()
    with h5py.File(tmp_path / "m.h5") as h:
        rec = json.loads(h.attrs["drkf_conf"])
    assert rec["matcher"] == "tiny" and rec["version"] == "tiny-1" and rec["limit"] is None
    assert rec["output"] == "matches-tiny_feats-synthetic"
    # Settings go through the conf; the output name encodes them.
    conf = {"model": {"name": "tiny", "limit": 5}}
    match.main(conf, p, f, tmp_path / "m5.h5")
    assert len(h5io.read_matches(tmp_path / "m5.h5", names[0], names[2])[0]) == 5
    assert confs.make_conf("tiny", limit=5)["output"] == "matches-tiny-limit5"
    for argv, msg in ((["--matcher", "tiny", "--ratio", "0.9"], "no setting ratio"),
                      (["--matcher", "broken"], "failed to load"),
                      (["--matcher", "bogus"], "not a drkf_sfm BaseMatcher"),
                      (["--matcher", "nope"], "unknown matcher conf 'nope'")):
        rc = cli.main(["match", "--features", str(f), "--pairs", str(p), "-o",
                       str(tmp_path / "x.h5"), *argv])
        err = capsys.readouterr().err
        assert rc == 2 and msg in err and "Traceback" not in err, err


def test_named_confs_and_the_recorded_conf():
    assert set(confs.conf_names()) >= {"mutual-nn", "mutual-nn-ratio", "mutual-nn-dist"}
    assert confs.make_conf() == {"output": "matches-mutual-nn",
                                 "model": {"name": "mutual-nn", "ratio": None, "max_distance": None}}
    c = confs.make_conf("mutual-nn-ratio", max_distance=0.7)
    assert c["output"] == "matches-mutual-nn-r0.9-d0.7"
    c["model"]["ratio"] = 0.5          # a caller's copy: the named conf is unchanged
    assert confs.make_conf("mutual-nn-ratio")["model"]["ratio"] == 0.9
    conf, matcher = confs.resolve({"model": {"name": "mutual-nn", "ratio": 0.9}})
    feats = {"output": "feats-sift-n300-r320", "model": {"name": "sift"}}
    # Byte for byte what files made before the plug-ins record, so they are extended.
    old = json.dumps({"output": "matches-mutual-nn-r0.9_feats-sift-n300-r320",
                      "matcher": "mutual-nn", "ratio": 0.9, "max_distance": None,
                      "features": feats}, sort_keys=True, separators=(",", ":"))
    assert confs.file_conf(conf, matcher, feats) == old
    with pytest.raises(UserError, match="no setting radius"):
        confs.resolve({"model": {"name": "mutual-nn", "radius": 3}})
    with pytest.raises(UserError, match="--ratio"):
        confs.make_conf(ratio=1.5)
    with pytest.raises(UserError, match="'model' section"):
        confs.resolve({"name": "mutual-nn"})


# ---------------------------------------------------------------- crash safety

SLOW_MATCH = """
import sys, time
from drkf_sfm.features import h5io
from drkf_sfm.matching import match
real = h5io.write_matches
def slow(*args, **kwargs):
    time.sleep(0.05)
    real(*args, **kwargs)
    print("wrote", flush=True)
h5io.write_matches = slow
match.main("mutual-nn-ratio", sys.argv[1], sys.argv[2], sys.argv[3], device="cpu")
"""


def _datasets(path: Path) -> dict[str, tuple[str, bytes]]:
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, (str(obj.dtype), obj[()].tobytes()))
                     if isinstance(obj, h5py.Dataset) else None)
    return out


def test_sigkill_mid_match_then_resume_is_identical(tmp_path):
    f = tmp_path / "f.h5"
    names = _synthetic_features(f, 7, 200)
    p = pairs.write_pairs(pairs.exhaustive(names), tmp_path / "p.txt")    # 21 pairs
    match.main("mutual-nn-ratio", p, f, tmp_path / "ref.h5", device="cpu")
    run = tmp_path / "run.h5"
    proc = subprocess.Popen([sys.executable, "-c", SLOW_MATCH, str(p), str(f), str(run)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for _ in range(5):
        assert proc.stdout.readline().strip() == "wrote", proc.stderr.read()[-2000:]
    time.sleep(0.03)                          # inside the next pair's write
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    with h5py.File(run, "r") as h:            # opens without h5clear after SIGKILL
        assert 5 <= len(h5io.list_names(h)) < 21
    match.main("mutual-nn-ratio", p, f, run, device="cpu")
    assert _datasets(run) == _datasets(tmp_path / "ref.h5")
    assert not list(tmp_path.glob("*.corrupt-*"))


def test_parallel_pairs_write_the_same_bytes_on_one_torch_thread_each(tmp_path, monkeypatch):
    f = tmp_path / "f.h5"
    names = _synthetic_features(f, 7, 200)
    p = pairs.write_pairs(pairs.exhaustive(names), tmp_path / "p.txt")    # 21 pairs
    match.main("mutual-nn-ratio", p, f, tmp_path / "one.h5", device="cpu", workers=1)
    seen = []
    real = MutualNN.match

    def spy(self, *a):
        seen.append((threading.current_thread().name, torch.get_num_threads()))
        time.sleep(0.01)    # long enough that the pool hands pairs to every thread
        return real(self, *a)

    monkeypatch.setattr(MutualNN, "match", spy)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        match.main("mutual-nn-ratio", p, f, tmp_path / "three.h5", device="cpu", workers=3)
        assert torch.get_num_threads() == 2                   # restored after the stage
    finally:
        torch.set_num_threads(before)
    assert len(seen) == 21 and {t for _, t in seen} == {1}    # one PyTorch thread per pair
    assert len({name for name, _ in seen}) == 3 and all(n.startswith("drkf-worker") for n, _ in seen)
    assert _datasets(tmp_path / "three.h5") == _datasets(tmp_path / "one.h5")
    with pytest.raises(UserError, match="workers"):
        match.main("mutual-nn-ratio", p, f, tmp_path / "zero.h5", device="cpu", workers=0)


def test_a_matcher_that_is_not_thread_safe_runs_one_pair_at_a_time(plugins, tmp_path,
                                                                     monkeypatch):
    threads = []
    real = TinyMatcher.match
    monkeypatch.setattr(TinyMatcher, "match",
                        lambda self, *a: threads.append(threading.current_thread()) or real(self, *a))
    f = tmp_path / "f.h5"
    names = _synthetic_features(f, 4, 30)
    p = pairs.write_pairs(pairs.exhaustive(names), tmp_path / "p.txt")
    match.main("tiny", p, f, tmp_path / "m.h5", device="cpu", workers=4)
    assert len(threads) == 6 and set(threads) == {threading.main_thread()}
    assert len(h5io.list_names(tmp_path / "m.h5")) == 6
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert type(local_executor(None, True, cuda)) is Executor      # a GPU: one pair at a time
    with local_executor(3, True, cpu) as ex:
        assert isinstance(ex, ThreadExecutor) and ex.workers == 3
