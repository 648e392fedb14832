"""Scale path: GPS pairs by a chunked exact neighbour search equal the n x n reference and
need no n x n matrix."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from drkf_sfm.matching.pairs import _brute_neighbors, nearest_neighbors


@pytest.mark.parametrize("layout", ["blob", "corridor", "grid"])
def test_neighbours_equal_the_dense_reference(layout):
    rng = np.random.default_rng(1)
    for trial in range(12):
        n = int(rng.integers(2, 400))
        if layout == "blob":
            xyz = rng.normal(size=(n, 3)) * [100, 50, 0]
        elif layout == "corridor":  # 1-D: the density guess is far off, margins must grow
            xyz = np.c_[rng.uniform(0, 3000, n), rng.normal(0, 2, n), np.zeros(n)]
        else:  # exact ties everywhere: broken by index, as the reference does
            g = np.arange(n)
            xyz = np.c_[(g % 13) * 10.0, (g // 13) * 20.0, np.zeros(n)]
        k = int(rng.choice([1, 4, 20]))
        radius = None if trial % 3 else float(rng.uniform(5, 80))
        got = nearest_neighbors(xyz, k, radius, chunk=int(rng.choice([5, 64])))
        assert got == _brute_neighbors(xyz, min(k, n - 1), radius), (layout, n, k, radius)
    xyz = rng.normal(size=(300, 3)) * [50, 50, 0]
    assert nearest_neighbors(xyz, None, 20.0) == _brute_neighbors(xyz, 299, 20.0)


def test_neighbours_memory_is_linear():
    """20,000 positions: an n x n float64 matrix would be 3.2 GB; the search stays far below."""
    rng = np.random.default_rng(0)
    n = 20_000
    xyz = np.c_[rng.uniform(0, 5000, n), rng.uniform(0, 4000, n), np.zeros(n)]
    tracemalloc.start()
    pairs = nearest_neighbors(xyz, 20, None)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert 20 * n // 2 <= len(pairs) <= 20 * n
    assert peak < 150e6, peak


def test_stage_peak_memory_is_the_stage_process_own(tmp_path):
    """The benchmark process's own peak (here a 600 MB buffer) must not show up as the
    stage's: a vfork + exec child inherits it in wait4's ru_maxrss."""
    from drkf_sfm.sim.scale import run_stage

    buffer = np.ones(600 * 2**20 // 8)
    run = run_stage("help", 1, ["--help"], tmp_path / "bench.log")
    del buffer
    assert run.ok and 20 < run.peak_rss_mb < 500, run
    assert "usage: drkf-sfm" in (tmp_path / "bench.log").read_text()


def test_runs_of_several_results_files_share_one_fit(tmp_path):
    from drkf_sfm.errors import UserError
    from drkf_sfm.sim.scale import StageRun, exponents, read_runs, write_results

    for n in (100, 1000):  # time proportional to n^1.5 in two separate files
        write_results(tmp_path / f"{n}.json", [StageRun("match", n, n ** 1.5, n ** 1.5, 1.0, True)],
                      {})
    runs = read_runs(tmp_path / "100.json") + read_runs(tmp_path / "1000.json")
    assert exponents(runs)["match"] == {"wall_s": 1.5, "cpu_s": 1.5}
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(UserError, match="not a scale benchmark"):
        read_runs(tmp_path / "bad.json")


def test_stages_left_out_need_their_files_from_an_earlier_run(tmp_path, monkeypatch):
    from drkf_sfm.errors import UserError
    from drkf_sfm.sim import scale

    timed = []
    monkeypatch.setattr(scale, "simulate", lambda conf, base: {})
    monkeypatch.setattr(scale, "run_stage", lambda stage, n, argv, log: timed.append(stage) or
                        scale.StageRun(stage, n, 1.0, 1.0, 1.0, True))
    with pytest.raises(UserError, match="extract is not run .* not in"):
        scale.bench_size(10, tmp_path, [], None, stages=("match",))
    base = tmp_path / "survey_10"
    for name in ("features.h5", "pairs.txt"):
        (base / name).write_text("")
    runs = scale.bench_size(10, tmp_path, [], None, stages=("match",))
    assert timed == ["match"] and [r.stage for r in runs] == ["simulate", "match"]
