"""Atomic writes: a failed write keeps the old file and leaves no temp file behind."""

import json

import numpy as np
import pytest

from drkf_sfm.atomic import atomic_path, write_json


def test_write_json_replaces_whole_file(tmp_path):
    path = tmp_path / "r.json"
    write_json(path, {"a": 1})
    write_json(path, {"b": [1, 2]})
    assert json.loads(path.read_text()) == {"b": [1, 2]}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_failed_write_keeps_previous_file_and_removes_temp(tmp_path):
    path = tmp_path / "f.npz"
    with atomic_path(path, ".npz") as tmp:
        np.savez(tmp, x=np.arange(3))
    with pytest.raises(RuntimeError):
        with atomic_path(path, ".npz") as tmp:
            np.savez(tmp, x=np.zeros(5))  # half-done work, then the writer dies
            raise RuntimeError("killed")
    assert np.load(path)["x"].tolist() == [0, 1, 2]
    assert [p.name for p in tmp_path.iterdir()] == ["f.npz"]


def test_unserialisable_json_leaves_no_file(tmp_path):
    with pytest.raises(TypeError):
        write_json(tmp_path / "x.json", {"a": object()})
    assert not list(tmp_path.iterdir())
