"""Distributed executor: a 2-worker local Dask or Ray cluster writes the same bytes as the local
run, a killed worker's shard is redone, and resume works. Each engine is skipped when it is not
installed (CI: .[test])."""

from __future__ import annotations

import os
import signal
import sys

import pytest

from drkf_sfm.errors import UserError
from drkf_sfm.executor import get_executor
from drkf_sfm.features import extract, h5io
from drkf_sfm.matching import match, pairs
from drkf_sfm.sim import SimConf, simulate

FEATURES = dict(resize_max=320, max_keypoints=512, device="cpu")


def test_executor_choices_are_checked(monkeypatch):
    with pytest.raises(UserError, match="must be one of"):
        get_executor("spark")
    with pytest.raises(UserError, match="--cluster needs"):
        get_executor("local", cluster="tcp://x:1")
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    with pytest.raises(UserError, match=r"drkf-sfm\[distributed\]"):
        get_executor("ray")


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("executor")
    simulate(SimConf(photos=10, width=320, height=240, texture="procedural", seed=2),
             root / "s", progress=False)
    images = root / "s" / "images"
    extract.main("sift", images, root / "features.h5", **FEATURES)
    pairs.main(images, root / "pairs.txt", num_neighbors=4)
    match.main("mutual-nn", root / "pairs.txt", root / "features.h5", root / "matches.h5",
               device="cpu")
    return root, images


@pytest.fixture(scope="module", params=["dask", "ray"])
def cluster(request):
    pytest.importorskip({"dask": "dask.distributed", "ray": "ray"}[request.param])
    with get_executor(request.param, workers=2) as ex:
        yield ex


def test_cluster_run_equals_local_run_byte_for_byte(local_run, cluster, tmp_path):
    root, images = local_run
    extract.main("sift", images, tmp_path / "features.h5", executor=cluster, **FEATURES)
    assert (tmp_path / "features.h5").read_bytes() == (root / "features.h5").read_bytes()
    match.main("mutual-nn", root / "pairs.txt", tmp_path / "features.h5",
               tmp_path / "matches.h5", device="cpu", executor=cluster)
    assert (tmp_path / "matches.h5").read_bytes() == (root / "matches.h5").read_bytes()


def test_killed_worker_shard_is_redone_and_resume_works(local_run, cluster, tmp_path,
                                                        monkeypatch):
    root, images = local_run
    names = sorted(p.name for p in images.glob("*.jpg"))
    # resume: a local run stopped after 3 images, continued on the cluster
    extract.main("sift", images, tmp_path / "features.h5", image_list=names[:3], **FEATURES)
    monkeypatch.setattr(extract, "EXTRACT_SHARD", 1)
    write, killed = h5io.write_features, []

    def write_then_kill(*args, **kwargs):
        write(*args, **kwargs)
        if not killed:  # shards are in flight on both workers: kill one mid-run
            pid = sorted(cluster.worker_pids().values())[0]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    monkeypatch.setattr(h5io, "write_features", write_then_kill)
    extract.main("sift", images, tmp_path / "features.h5", image_list=names,
                 executor=cluster, **FEATURES)
    assert killed
    assert h5io.list_names(tmp_path / "features.h5") == names
    for n in names:
        got, want = (h5io.read_features(root / "features.h5", n),
                     h5io.read_features(tmp_path / "features.h5", n))
        assert all((got[k] == want[k]).all() for k in ("keypoints", "descriptors", "scores"))
