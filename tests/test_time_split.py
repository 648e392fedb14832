"""The map stage's time split (sfm.time_limit, sfm.map_stage): the first attempt cannot starve
the recovery rungs, each rung gets its own share, and a pass that stops progressing is stopped
with its models kept."""

from __future__ import annotations

import json
import time

import pytest

from drkf_sfm import cli
from drkf_sfm.sfm import map_stage, mapping, time_limit
from drkf_sfm.sfm.time_limit import Deadline
from drkf_sfm.sim import SimConf, simulate

SURVEY = SimConf(photos=12, texture="procedural", seed=5, overlap=0.75, sidelap=0.6)


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    """A small simulated survey through reconstruct (SIFT, auto lens): images and database."""
    root = tmp_path_factory.mktemp("split")
    simulate(SURVEY, root / "survey", progress=False)
    out = root / "out"
    assert cli.main(["reconstruct", str(root / "survey" / "images"), "-o", str(out),
                     "--features", "sift", "--max-keypoints", "1024", "--resize-max", "640",
                     "--num-neighbors", "6", "--no-ortho"]) == 0
    return {"images": root / "survey" / "images", "database": out / "database.db"}


def test_a_share_never_passes_its_parent():
    stage = Deadline(100)
    first = stage.share(time_limit.FIRST_ATTEMPT_SHARE)
    share = 100 * time_limit.FIRST_ATTEMPT_SHARE
    assert share - 0.5 < first.limit_s <= share and first.end <= stage.end
    assert stage.share(2.0).end == stage.end  # a share cannot outlast the stage
    assert Deadline(None).share(0.5).limit_s is None and Deadline(None).stall_s() is None
    assert first.stall_s() == max(time_limit.STALL_MIN_S, time_limit.STALL_SHARE * 100)
    short = Deadline(0.05).share(1.0)
    time.sleep(0.1)
    assert short.passed() and short.parent.reached


def test_a_first_attempt_that_cannot_finish_leaves_the_rungs_their_time(survey, tmp_path,
                                                                       monkeypatch):
    """The first attempt runs until its share of the limit is spent (a mapper that needed more,
    as a fragmenting survey's did); every applicable rung still runs, each within its share."""
    real = mapping.run_mapping
    calls = []

    def first_never_finishes(*args, deadline=None, **kwargs):
        calls.append(deadline)
        if len(calls) == 1:  # the first attempt: spends its whole share and builds nothing
            kwargs["notes"]["mapping_focal"] = {"held": False, "reason": "the test's"}
            while not deadline.passed():
                time.sleep(0.05)
            return None
        return real(*args, deadline=deadline, **kwargs)

    monkeypatch.setattr(mapping, "run_mapping", first_never_finishes)
    out = tmp_path / "split"
    limit = 60.0
    t0 = time.monotonic()
    cli.main(["map", str(survey["images"]), "--database", str(survey["database"]), "-o", str(out),
              "--map-time-limit", str(limit), "--no-ortho", "--keep-going", "--recover", "always"])
    elapsed = time.monotonic() - t0
    report = json.loads((out / "report.json").read_text())
    tried = report["recovery"]["tried"]
    # nothing placed: the gps-seeded mapper goes first, then the focal held and strong priors
    assert [a["attempt"] for a in tried] == ["first", "gps-seeded", "focal-held", "strong-priors"]
    assert "stopped" not in report["recovery"]
    assert tried[0]["seconds"] == pytest.approx(time_limit.FIRST_ATTEMPT_SHARE * limit, abs=2.0)
    assert all(a["registered"] == 12 for a in tried[1:])  # the rungs had time to map it all
    assert elapsed < limit + 20
    # each rung was given a share of what the first attempt left, never the whole of it
    rung_limits = [d.limit_s for d in calls[1:]]
    assert all(lim <= (1 - time_limit.FIRST_ATTEMPT_SHARE) * limit + 1 for lim in rung_limits)


def test_a_pass_that_stops_growing_is_stopped_with_its_models_kept(survey, tmp_path, monkeypatch):
    """The stall watch cancels the incremental mapper through pycolmap's cancellation token;
    the models it had built are read back from disk and the stop is recorded."""

    class StallAtFive(mapping.Stall):  # deterministic: 'no progress' once 5 photos are in
        def registered(self, size):
            super().registered(size)
            if size >= 5:
                self.stalled = True
                self.token.cancel()

    monkeypatch.setattr(mapping, "Stall", StallAtFive)
    deadline = Deadline(300)
    rec = mapping.run_mapping(survey["database"], survey["images"], tmp_path / "sparse" / "0",
                              deadline=deadline, rescue=False)
    assert rec is not None and 5 <= rec.num_reg_images() < 12
    assert deadline.note()["stalled_after_s"] == deadline.stall_s()
    assert mapping.is_complete(tmp_path / "sparse" / "0")


def test_the_stall_watch_fires_only_without_progress():
    stall = mapping.Stall(0.2, num_images=10)
    with stall:
        for size in (2, 3, 4):
            stall.registered(size)
            time.sleep(0.1)
        assert not stall.token.is_cancelled
        stall.registered(2)  # a new small model is no progress
        time.sleep(0.5)
    assert stall.token.is_cancelled and stall.stalled
    done = mapping.Stall(0.05, num_images=3)
    with done:
        done.registered(3)  # every photo in: never stopped
        time.sleep(0.3)
    assert not done.token.is_cancelled


def test_a_focal_far_from_its_prior_makes_every_rung_hold_it():
    assert map_stage.focal_ran_away({"focal_vs_prior": {"1": {"ratio": 7.5}}})
    assert map_stage.focal_ran_away({"focal_vs_prior": {"1": {"ratio": 0.5}}})
    assert not map_stage.focal_ran_away({"focal_vs_prior": {"1": {"ratio": 1.04}}})
    assert not map_stage.focal_ran_away({})


def test_a_first_attempt_mapped_again_held_gets_no_focal_rung(survey):
    """The focal bound already mapped the first attempt again with the focal held: no rung
    holds it once more or frees it to run away again, and every later rung holds it."""
    from types import SimpleNamespace

    from drkf_sfm.sfm import camera_model

    stage = SimpleNamespace(camera_model=camera_model.AUTO, database_path=survey["database"],
                            use_priors=True, mapper="incremental", gps={"a.jpg": (1.0, 2.0, 3.0)})

    def rungs(mapping_focal):
        report = {"verdict": {"registered_consistent": 12, "inconsistent": []},
                  "mapping_focal": mapping_focal}
        first = SimpleNamespace(hold_focal=False, options={}, report=report)
        return map_stage._rungs(first, stage, 12)

    bounded = rungs({"held": True, "ran_to_x_exif": 0.4})
    assert [r[0] for r in bounded] == ["gps-seeded", "strong-priors"]
    assert all(r[2] for r in bounded)
    free = rungs({"held": False})
    assert [r[0] for r in free] == ["focal-held", "gps-seeded", "strong-priors"]
    assert not any(r[2] for r in free[1:])
