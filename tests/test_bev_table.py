"""pipelines/bev_table.py: rotation ranges, the per-method row and the paired comparison."""

from __future__ import annotations

import json

import pytest

from conftest import load_pipeline

bt = load_pipeline("bev_table")


def _rec(rot, err, synthetic=False):
    return {"rotation_deg": rot, "synthetic": synthetic, "err_rot": err, "err_trans": err,
            "n_matches": 100, "n_inliers": 40, "match_precision": 0.5}


def test_near_axis():
    assert bt.near_axis(0.0) and bt.near_axis(359.0) and bt.near_axis(165.0) and bt.near_axis(200.0)
    assert not bt.near_axis(90.0) and not bt.near_axis(21.0) and not bt.near_axis(300.0)


def test_table_splits_by_source_and_range(tmp_path):
    # near-axis real pair perfect, other real pair failed, synthetic pair at 5.5 (half the thresholds)
    recs = [_rec(3.0, 0.0), _rec(90.0, None), _rec(120.0, 5.5, synthetic=True)]
    (tmp_path / "pairs-m.json").write_text(json.dumps(recs))
    line = bt.table([tmp_path]).splitlines()[-1]
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[:2] == ["m", "3"]
    assert float(cells[4]) == pytest.approx((1.0 + 0.0 + 0.5) / 3)  # both, overall
    assert float(cells[5]) == pytest.approx(0.5)   # real: one perfect, one failed
    assert float(cells[6]) == pytest.approx(0.5)   # synthetic: below thresholds 6..10
    assert (float(cells[7]), float(cells[8])) == (1.0, 0.0)
    with pytest.raises(SystemExit):
        bt.table([tmp_path], ["other"])


def test_turn_and_ranges_table(tmp_path):
    assert (bt.turn_deg(350.0), bt.turn_deg(190.0), bt.turn_deg(0.0)) == (10.0, 170.0, 0.0)
    # 0 and 330 are upright (perfect), 45 half right, 90 failed, 200 (turned 160) perfect
    recs = [_rec(0.0, 0.0), _rec(330.0, 0.0), _rec(45.0, 5.5), _rec(90.0, None),
            _rec(200.0, 0.0, synthetic=True)]
    (tmp_path / "pairs-m.json").write_text(json.dumps(recs))
    out = bt.table([tmp_path], ranges=True).splitlines()
    assert out[0].startswith("| method | both: 0-30 deg | both: 30-60 deg")
    cells = [c.strip() for c in out[-1].strip("|").split("|")]
    assert cells == ["m", "1.000 (2)", "0.500 (1)", "0.000 (1)", "1.000 (1)"]
    assert bt.main([str(tmp_path), "--ranges"]) == 0


def test_paired_counts(tmp_path):
    def write(name, errs):
        d = tmp_path / name
        d.mkdir()
        lines = [json.dumps({"key": f"k{i}", "record": {"err_rot": e, "err_trans": e}})
                 for i, e in enumerate(errs)]
        (d / "pairs.jsonl").write_text("\n".join(lines) + "\n")
        return d

    a = write("a", [1.0, 1.0, 1.0, 9.0])
    b = write("b", [1.0, 9.0, None, 1.0, 2.0])  # k4 is not common
    out = bt.paired(a, b)
    assert out.startswith("4 common pairs") and "only a 2, only b 1" in out
    assert "p = 1.000" in out
