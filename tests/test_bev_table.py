"""The BEV tables of pipelines/bev_table.py (bench.tables): ranges, the per-method row, the
paired comparison, the readers of bev-eval's files, and the script itself."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from drkf_sfm.bench import bev, tables
from drkf_sfm.errors import UserError

SCRIPT = Path(__file__).resolve().parents[1] / "pipelines" / "bev_table.py"


def _rec(rot, err, synthetic=False):
    return {"rotation_deg": rot, "synthetic": synthetic, "err_rot": err, "err_trans": err,
            "n_matches": 100, "n_inliers": 40, "match_precision": 0.5}


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip("|").split("|")]


def test_near_axis():
    near = tables.near_axis
    assert near(0.0) and near(359.0) and near(165.0) and near(200.0)
    assert not near(90.0) and not near(21.0) and not near(300.0)


def test_table_splits_by_source_and_range(tmp_path):
    # near-axis real pair perfect, other real pair failed, synthetic pair at 5.5 (half the thresholds)
    recs = [_rec(3.0, 0.0), _rec(90.0, None), _rec(120.0, 5.5, synthetic=True)]
    (tmp_path / "pairs-m.json").write_text(json.dumps(recs))
    out = tables.bev_source_table(bev.method_records([tmp_path]))
    assert out.splitlines()[0] == tables.BEV_SOURCE_HEADER.splitlines()[0]
    cells = _cells(out.splitlines()[-1])
    assert cells[:2] == ["m", "3"]
    assert float(cells[4]) == pytest.approx((1.0 + 0.0 + 0.5) / 3)  # both, overall
    assert float(cells[5]) == pytest.approx(0.5)   # real: one perfect, one failed
    assert float(cells[6]) == pytest.approx(0.5)   # synthetic: below thresholds 6..10
    assert (float(cells[7]), float(cells[8])) == (1.0, 0.0)
    assert cells[9:] == ["0.500", "100 / 40"]
    with pytest.raises(UserError, match="no pairs-other.json"):
        bev.method_records([tmp_path], ["other"])


def test_method_records_first_folder_wins_and_order(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "pairs-x.json").write_text(json.dumps([_rec(0.0, 0.0)]))
    (b / "pairs-x.json").write_text(json.dumps([_rec(0.0, 0.0)] * 2))
    (b / "pairs-w.json").write_text(json.dumps([_rec(0.0, None)]))
    found = bev.method_records([a, b])
    assert list(found) == ["w", "x"] and len(found["x"]) == 1
    assert list(bev.method_records([a, b], ["x", "w"])) == ["x", "w"]


def test_a_method_spec_is_found_under_its_file_name(tmp_path):
    """bev-eval writes ``drkf-v3+mutual-nn-steered-subset@ratio=0.9`` as a file-safe name; the
    tables take the spec as it was given on the command line."""
    spec = "drkf-v3+mutual-nn-steered-subset@ratio=0.9"
    (tmp_path / "pairs-drkf-v3_mutual-nn-steered-subset_ratio_0.9.json").write_text(json.dumps([_rec(0.0, 0.0)]))
    assert list(bev.method_records([tmp_path], [spec])) == [spec]


def test_turn_and_ranges_table(tmp_path):
    turn = tables.turn_deg
    assert (turn(350.0), turn(190.0), turn(0.0)) == (10.0, 170.0, 0.0)
    # 0 and 330 are upright (perfect), 45 half right, 90 failed, 200 (turned 160) perfect
    recs = [_rec(0.0, 0.0), _rec(330.0, 0.0), _rec(45.0, 5.5), _rec(90.0, None),
            _rec(200.0, 0.0, synthetic=True)]
    out = tables.bev_ranges_table({"m": recs}).splitlines()
    assert out[0].startswith("| method | both: 0-30 deg | both: 30-60 deg")
    assert _cells(out[-1]) == ["m", "1.000 (2)", "0.500 (1)", "0.000 (1)", "1.000 (1)"]
    assert _cells(tables.bev_ranges_row("m", recs[:1]))[2:] == ["-", "-", "-"]


def _cache(tmp_path: Path, name: str, errs: list) -> Path:
    d = tmp_path / name
    d.mkdir()
    lines = [json.dumps({"key": f"k{i}", "record": {"err_rot": e, "err_trans": e}})
             for i, e in enumerate(errs)]
    (d / "pairs.jsonl").write_text("\n".join(lines) + "\n")
    return d


def test_paired_counts(tmp_path):
    a = _cache(tmp_path, "a", [1.0, 1.0, 1.0, 9.0])
    b = _cache(tmp_path, "b", [1.0, 9.0, None, 1.0, 2.0])  # k4 is not common
    out = tables.paired_comparison(bev.cached_records(a), bev.cached_records(b), "a", "b")
    assert out.startswith("4 common pairs") and "only a 2, only b 1" in out
    assert "p = 1.000" in out
    with pytest.raises(UserError, match="does not exist"):
        bev.cached_records(tmp_path / "none")


def test_sign_test_p():
    assert tables.sign_test_p(0, 0) == 1.0
    assert tables.sign_test_p(0, 4) == pytest.approx(0.125)  # 2 / 2^4
    assert tables.sign_test_p(10, 0) == pytest.approx(2 / 1024)
    assert tables.sign_test_p(3, 3) == 1.0


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True)


def test_script_prints_the_library_tables(tmp_path):
    recs = [_rec(0.0, 0.0), _rec(45.0, 5.5), _rec(200.0, 0.0, synthetic=True)]
    (tmp_path / "pairs-m.json").write_text(json.dumps(recs))
    r = _run(str(tmp_path), "--ranges")
    assert r.returncode == 0 and r.stdout == tables.bev_ranges_table({"m": recs}) + "\n"
    r = _run(str(tmp_path))
    assert r.returncode == 0 and r.stdout == tables.bev_source_table({"m": recs}) + "\n"
    r = _run(str(tmp_path), "--methods", "nope")
    assert r.returncode == 1 and r.stderr.startswith("bev_table: error: no pairs-nope.json in ")
    a, b = _cache(tmp_path, "a", [1.0]), _cache(tmp_path, "b", [9.0])
    r = _run("--paired", str(a), str(b))
    assert r.returncode == 0 and "only a 1, only b 0" in r.stdout
    assert _run().returncode == 2
