"""Recovery rungs (sfm.map_stage): every rung is a real mapping of the database, recorded in
report.json, and the attempt kept is the best by the verdict's checks."""

from __future__ import annotations

import json

import pytest

from drkf_sfm import cli
from drkf_sfm.sfm import map_stage, verdict


@pytest.fixture
def run(caliterra_recon):
    return caliterra_recon


def test_always_tries_every_rung_and_keeps_the_best(run, tmp_path):
    out = tmp_path / "recovered"
    code = cli.main(["map", str(run["images"]), "--database", str(run["out"] / "database.db"),
                     "--output", str(out), "--recover", "always"])
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    rec = report["recovery"]
    names = [a["attempt"] for a in rec["tried"]]
    assert names[0] == "first" and len(names) >= 2
    assert set(names[1:]) <= set(map_stage.RUNGS)
    assert "strong-priors" in names  # the subset has GPS priors
    for a in rec["tried"]:
        assert a["verdict"] in (verdict.GOOD, verdict.SUSPECT, verdict.FAILED)
        assert (a["attempt"] == "first") or (out / "recovery" / a["attempt"] / "sparse" / "0").is_dir()
    order = {verdict.GOOD: 0, verdict.SUSPECT: 1, verdict.FAILED: 2}
    kept = next(a for a in rec["tried"] if a["attempt"] == rec["kept"])
    assert all((order[kept["verdict"]], -kept["placed"]) <= (order[a["verdict"]], -a["placed"])
               for a in rec["tried"])
    assert report["verdict"]["verdict"] == kept["verdict"]
    # the rungs' time is the map stage's
    assert report["timings_s"]["map"] >= sum(a["seconds"] for a in rec["tried"][1:])


def test_a_good_first_model_tries_nothing(run):
    report = json.loads((run["out"] / "report.json").read_text())
    assert report["verdict"]["verdict"] == verdict.GOOD
    assert "recovery" not in report
