"""features.h5 / matches.h5: hloc layout, round trips, hloc files, conf guard, crash repair."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from drkf_sfm.errors import UserError
from drkf_sfm.features import h5io

CONF = json.dumps({"output": "feats-test-n10", "model": {"name": "test"}})


def _pred(n: int, d: int = 8, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(n, d)).astype(np.float32)
    return {"keypoints": rng.uniform(0, 100, (n, 2)).astype(np.float32),
            "scores": rng.uniform(0, 1, n).astype(np.float32),
            "descriptors": desc / np.linalg.norm(desc, axis=1, keepdims=True)}


def test_feature_layout_is_hlocs(tmp_path):
    path = tmp_path / "f.h5"
    pred = _pred(5, d=8)
    with h5io.open_output(path, "features", CONF) as f:
        h5io.write_features(f, "db/sub/1.jpg", pred, (640, 480), uncertainty=2.5)
        h5io.write_features(f, "top.png", _pred(3, d=8, seed=1), (10, 20))
    with h5py.File(path, "r") as f:
        # Nested names are nested groups, as hloc's list_h5_names expects.
        assert isinstance(f["db"], h5py.Group) and isinstance(f["db/sub"], h5py.Group)
        g = f["db/sub/1.jpg"]
        assert g["keypoints"].dtype == np.float32 and g["keypoints"].shape == (5, 2)
        assert g["scores"].dtype == np.float32 and g["scores"].shape == (5,)
        assert g["descriptors"].dtype == np.float32 and g["descriptors"].shape == (8, 5)  # D x N
        assert g["image_size"].dtype == np.int64 and list(g["image_size"][()]) == [640, 480]
        assert g["keypoints"].attrs["uncertainty"] == 2.5
        assert json.loads(f.attrs["drkf_conf"])["output"] == "feats-test-n10"
    assert h5io.list_names(path) == ["db/sub/1.jpg", "top.png"]
    back = h5io.read_features(path, "db/sub/1.jpg")
    np.testing.assert_array_equal(back["keypoints"], pred["keypoints"])
    np.testing.assert_array_equal(back["scores"], pred["scores"])
    np.testing.assert_array_equal(back["descriptors"], pred["descriptors"].T)
    assert list(back["image_size"]) == [640, 480]
    with pytest.raises(KeyError):
        h5io.read_features(path, "nope.jpg")


def test_names_to_pair_matches_hloc():
    assert h5io.names_to_pair("db/1.jpg", "q/2.jpg") == "db-1.jpg/q-2.jpg"
    assert h5io.names_to_pair_old("a.jpg", "b.jpg") == "a.jpg_b.jpg"


def test_matches_round_trip_either_order(tmp_path):
    path = tmp_path / "m.h5"
    m0 = np.array([2, -1, 0, 1], np.int32)
    s0 = np.array([0.9, 0.0, 0.8, 0.7], np.float32)
    with h5io.open_output(path, "matches", CONF) as f:
        h5io.write_matches(f, "x/a.jpg", "b.jpg", m0, s0)
    with h5py.File(path, "r") as f:
        g = f[h5io.names_to_pair("x/a.jpg", "b.jpg")]
        assert g["matches0"].dtype == np.int32 and g["matching_scores0"].dtype == np.float32
    m, s = h5io.read_matches(path, "x/a.jpg", "b.jpg")
    assert m.dtype == np.int64 and m.tolist() == [[0, 2], [2, 0], [3, 1]]
    np.testing.assert_allclose(s, [0.9, 0.8, 0.7])
    m_rev, s_rev = h5io.read_matches(path, "b.jpg", "x/a.jpg")
    assert m_rev.tolist() == [[2, 0], [0, 2], [1, 3]]
    assert h5io.has_pair(path, "b.jpg", "x/a.jpg") and not h5io.has_pair(path, "b.jpg", "c.jpg")
    with pytest.raises(KeyError):
        h5io.read_matches(path, "b.jpg", "c.jpg")


def test_reads_hloc_written_files(tmp_path):
    """hloc as_half files: float16 keypoints/descriptors, int16 matches0, keypoint_scores,
    the old '_' pair separator, no drkf attributes."""
    feats, matches = tmp_path / "feats.h5", tmp_path / "matches.h5"
    with h5py.File(feats, "w") as f:
        g = f.create_group("db/1.jpg")
        g.create_dataset("keypoints", data=np.array([[1000.5, 2.25], [3, 4]], np.float16))
        g.create_dataset("descriptors", data=np.ones((4, 2), np.float16) * 0.5)
        g.create_dataset("keypoint_scores", data=np.array([0.5, 0.25], np.float16))
        g.create_dataset("image_size", data=np.array([2000, 1000]))
    with h5py.File(matches, "w") as f:
        g = f.create_group(h5io.names_to_pair("db/1.jpg", "2.jpg"))
        g.create_dataset("matches0", data=np.array([-1, 7], np.int16))
        g.create_dataset("matching_scores0", data=np.array([0, 0.5], np.float16))
        g = f.create_group(h5io.names_to_pair_old("3.jpg", "4.jpg"))
        g.create_dataset("matches0", data=np.array([1, 0], np.int16))
        g.create_dataset("matching_scores0", data=np.array([0.25, 0.75], np.float16))
    assert h5io.list_names(feats) == ["db/1.jpg"]
    r = h5io.read_features(feats, "db/1.jpg")
    assert r["keypoints"].dtype == np.float32 and r["keypoints"][0].tolist() == [1000.5, 2.25]
    assert r["descriptors"].shape == (4, 2) and r["descriptors"].dtype == np.float32
    assert r["scores"].tolist() == [0.5, 0.25]
    m, s = h5io.read_matches(matches, "2.jpg", "db/1.jpg")  # reversed: columns swapped
    assert m.tolist() == [[7, 1]] and s.tolist() == [0.5]
    m, s = h5io.read_matches(matches, "4.jpg", "3.jpg")  # old separator, reversed
    assert m.tolist() == [[1, 0], [0, 1]] and s.tolist() == [0.25, 0.75]
    with pytest.raises(UserError, match="not written by drkf-sfm"):
        h5io.open_output(feats, "features", CONF)


def test_conf_mismatch_raises_naming_both(tmp_path):
    path = tmp_path / "f.h5"
    with h5io.open_output(path, "features", CONF) as f:
        h5io.write_features(f, "a.jpg", _pred(2), (4, 4))
    other = json.dumps({"output": "feats-other-n20", "model": {"name": "other"}})
    with pytest.raises(UserError) as e:
        h5io.open_output(path, "features", other)
    assert "feats-test-n10" in str(e.value) and "feats-other-n20" in str(e.value)
    with pytest.raises(UserError, match="features file, not a matches"):
        h5io.open_output(path, "matches", CONF)
    with h5io.open_output(path, "features", other, overwrite=True) as f:  # overwrite starts afresh
        assert len(f) == 0


def test_half_written_groups_are_removed_on_reopen(tmp_path, caplog):
    path = tmp_path / "f.h5"
    with h5io.open_output(path, "features", CONF) as f:
        h5io.write_features(f, "good.jpg", _pred(3), (8, 8))
        h5io.write_features(f, "dir/good2.jpg", _pred(3), (8, 8))
        g = f.create_group("dir/half.jpg")  # what a crash mid-write leaves: no done-marker
        g.create_dataset("keypoints", data=np.zeros((3, 2), np.float32))
        f.create_group("empty_dir/x")  # crash right after creating the group
    assert h5io.list_names(path) == ["dir/good2.jpg", "good.jpg"]  # readers skip it already
    with caplog.at_level(logging.WARNING):
        with h5io.open_output(path, "features", CONF) as f:
            assert "dir/half.jpg" not in f and "empty_dir" not in f
            assert "good.jpg" in f and "dir/good2.jpg" in f
    assert "half-written" in caplog.text


def test_unreadable_file_is_moved_aside(tmp_path, caplog):
    path = tmp_path / "f.h5"
    path.write_bytes(os.urandom(4096))
    with caplog.at_level(logging.WARNING):
        with h5io.open_output(path, "features", CONF) as f:
            h5io.write_features(f, "a.jpg", _pred(2), (4, 4))
    aside = list(tmp_path.glob("f.h5.corrupt-*"))
    assert len(aside) == 1 and aside[0].stat().st_size == 4096
    assert "cannot be opened" in caplog.text
    assert h5io.list_names(path) == ["a.jpg"]


_WRITER = """
import sys, numpy as np
from drkf_sfm.features import h5io
f = h5io.open_output(sys.argv[1], "features", sys.argv[2])
rng = np.random.default_rng(0)
i = 0
while True:
    d = rng.normal(size=(2000, 128)).astype(np.float32)
    h5io.write_features(f, f"d{i % 7}/img{i:05d}.jpg", {"keypoints": rng.uniform(0, 9, (2000, 2)),
                        "scores": np.ones(2000), "descriptors": d}, (10, 10))
    if i == 3:
        print("ready", flush=True)
    i += 1
"""


def test_sigkill_mid_write_leaves_a_usable_file(tmp_path):
    """Kill a writer at an arbitrary moment: reopening repairs, every listed image reads back."""
    path = tmp_path / "f.h5"
    for delay in (0.05, 0.3):
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), CONF],
                                stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(delay)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        with h5io.open_output(path, "features", CONF) as f:
            names = h5io.list_names(f)
            assert len(names) >= 4
            for name in names:
                r = h5io.read_features(f, name)
                assert r["descriptors"].shape == (128, 2000)
        assert not list(tmp_path.glob("*.corrupt-*"))


def test_objects_past_a_stale_end_of_file_are_salvaged(tmp_path, caplog):
    """A SIGKILL can leave the superblock's end-of-file address older than the objects written
    after it (HDF5 then reads neither them nor the links to them): reopening keeps every item
    written before, warns, and the file can be extended."""
    path = tmp_path / "f.h5"
    with h5io.open_output(path, "features", CONF) as f:
        for i in range(3):
            h5io.write_features(f, f"d0/a{i}.jpg", _pred(50), (4, 4))
    size = path.stat().st_size
    with h5io.open_output(path, "features", CONF) as f:
        for i in range(3):
            h5io.write_features(f, f"d{i % 2}/b{i}.jpg", _pred(50), (4, 4))
    with open(path, "r+b") as fh:  # superblock v0: the end-of-file address is at byte 40
        fh.seek(40)
        assert int.from_bytes(fh.read(8), "little") == path.stat().st_size
        fh.seek(40)
        fh.write(size.to_bytes(8, "little"))
    with h5py.File(path, "r") as f, pytest.raises(KeyError):  # what repair used to crash on
        f["d1"]
    with caplog.at_level("WARNING"), h5io.open_output(path, "features", CONF) as f:
        assert h5io.list_names(f) == ["d0/a0.jpg", "d0/a1.jpg", "d0/a2.jpg"]
        assert h5io.read_features(f, "d0/a2.jpg")["descriptors"].shape == (8, 50)
        h5io.write_features(f, "d1/c.jpg", _pred(50), (4, 4))
    assert "kept its 3 complete item(s)" in caplog.text
    assert h5io.list_names(path) == ["d0/a0.jpg", "d0/a1.jpg", "d0/a2.jpg", "d1/c.jpg"]
    assert not list(tmp_path.glob("*.salvage"))


def test_file_held_by_another_process_is_not_renamed(tmp_path):
    path = tmp_path / "f.h5"
    with h5io.open_output(path, "features", CONF) as f:
        h5io.write_features(f, "a.jpg", _pred(2), (4, 4))
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time, h5py; "
                               "f = h5py.File(sys.argv[1], 'a'); print('held', flush=True); "
                               "time.sleep(30)", str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(UserError, match="open in another process"):
            h5io.open_output(path, "features", CONF)
    finally:
        holder.kill()
        holder.wait()
    assert not list(tmp_path.glob("*.corrupt-*"))
    assert h5io.list_names(path) == ["a.jpg"]


def test_image_without_keypoints_round_trips(tmp_path):
    path = tmp_path / "f.h5"
    empty = {"keypoints": np.zeros((0, 2)), "scores": np.zeros(0), "descriptors": np.zeros((0, 128))}
    with h5io.open_output(path, "features", CONF) as f:
        h5io.write_features(f, "blank.png", empty, (64, 48))
    r = h5io.read_features(path, "blank.png")
    assert r["keypoints"].shape == (0, 2) and r["descriptors"].shape == (128, 0)
    assert h5io.list_names(path) == ["blank.png"]
    with pytest.raises(ValueError):
        h5io.write_features(path, "bad.png", {**empty, "descriptors": np.zeros((3, 128))}, (1, 1))


def test_marked_but_incomplete_groups_are_repaired(tmp_path, caplog):
    """HDF5 may write metadata out of order before a SIGKILL: a done-marked group can lack a
    dataset or hold arrays of different lengths. Reopening removes such groups."""
    path = tmp_path / "f.h5"
    with h5io.open_output(path, "features", CONF) as f:
        for name in ("a.jpg", "b.jpg", "c.jpg"):
            h5io.write_features(f, name, _pred(5), (4, 4))
        del f["b.jpg/descriptors"]
        del f["c.jpg/scores"]
        f["c.jpg"].create_dataset("scores", data=np.ones(3, np.float32))
    with caplog.at_level(logging.WARNING):
        with h5io.open_output(path, "features", CONF) as f:
            assert h5io.list_names(f) == ["a.jpg"]
    assert "removed 2 half-written" in caplog.text
