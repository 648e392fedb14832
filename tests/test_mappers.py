"""Each mapper (incremental, global, hierarchical, gps-seeded) reconstructs a small simulated survey and
recovers the true poses; every model is geo-registered."""

from __future__ import annotations

import json

import pytest

from drkf_sfm.errors import UserError
from drkf_sfm.sfm import reconstruct
from drkf_sfm.sim import SimConf, pose_errors, simulate

# 12 photos, 3 strips: small enough for SIFT + all three mappers on 2 cores.
SURVEY = SimConf(photos=12, texture="procedural", seed=5, overlap=0.75, sidelap=0.6)
SETTINGS = dict(features="sift", max_keypoints=1024, resize_max=640, num_neighbors=6,
                camera_model="PINHOLE", device="cpu")
# hierarchical: force a split into two clusters of this tiny survey, so merging is exercised
MAPPER_OPTIONS = {"hierarchical": {"clustering_options.leaf_max_num_images": 8,
                                   "clustering_options.image_overlap": 4}}


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    root = tmp_path_factory.mktemp("mappers")
    truth = simulate(SURVEY, root / "survey", progress=False)
    return {"images": root / "survey" / "images", "truth": truth, "out": root / "out"}


@pytest.mark.parametrize("mapper", ["incremental", "global", "hierarchical", "gps-seeded"])
def test_mapper_recovers_true_poses(survey, mapper):
    # One output folder: the first mapper runs every stage, the others only map again.
    rec = reconstruct.run(survey["images"], survey["out"], mapper=mapper,
                          mapper_options=MAPPER_OPTIONS.get(mapper, {}), **SETTINGS)
    assert rec is not None and rec.num_reg_images() == len(survey["truth"].names)
    err = pose_errors(rec, survey["truth"])
    # GPS priors (1 m / 2 m noise) and nadir self-calibration bound the accuracy: ~1 % of the
    # flying height measured, 3 % allowed; rotations within a degree.
    assert err["position_rel_altitude"]["median"] < 0.03, err
    assert err["rotation_deg"]["median"] < 1.0, err
    report = json.loads((survey["out"] / "report.json").read_text())
    assert report["settings"]["mapper"] == mapper
    assert report["georegistration"]["registered"], report["georegistration"]


def test_unknown_mapper_is_a_user_error(tmp_path, capsys):
    with pytest.raises(UserError, match="mapper must be one of"):
        reconstruct.ReconstructConf(mapper="magic").check()
    with pytest.raises(UserError, match="--hold-focal needs --camera-model auto"):
        reconstruct.ReconstructConf(hold_focal=True, camera_model="PINHOLE").check()
    from drkf_sfm import cli

    (tmp_path / "database.db").touch()
    assert cli.main(["map", str(tmp_path), "--database", str(tmp_path / "database.db"), "-o",
                     str(tmp_path / "out"), "--hold-focal", "--camera-model", "keep"]) == 2
    assert "--hold-focal needs --camera-model auto" in capsys.readouterr().err
    from drkf_sfm.sfm.mapping import set_options
    import pycolmap

    with pytest.raises(UserError, match="GlobalPipelineOptions"):
        set_options(pycolmap.GlobalPipelineOptions(), {"nope": 1}, "pycolmap.GlobalPipelineOptions")


def test_mapper_option_values_as_a_user_types_them():
    import pycolmap

    from drkf_sfm.sfm.cli import _parse_options
    from drkf_sfm.sfm.mapping import set_options

    opts = _parse_options(["use_robust_loss_on_prior_position=False", "ba_global_frames_ratio=1.2",
                           "mapper.init_min_num_inliers=50", "snapshot_path=/tmp/x"])
    assert opts == {"use_robust_loss_on_prior_position": False, "ba_global_frames_ratio": 1.2,
                    "mapper.init_min_num_inliers": 50, "snapshot_path": "/tmp/x"}
    o = set_options(pycolmap.IncrementalPipelineOptions(), opts)
    assert o.use_robust_loss_on_prior_position is False and o.mapper.init_min_num_inliers == 50
    with pytest.raises(UserError, match=r"init_min_num_inliers='many': expects a int") as e:
        set_options(pycolmap.IncrementalPipelineOptions(), {"mapper.init_min_num_inliers": "many"})
    assert len(str(e.value)) < 200  # not pybind11's dump of every option
    # the hierarchical mapper keeps its clusters' incremental settings one level down
    from drkf_sfm.sfm.mapping import hierarchical_options

    h = pycolmap.HierarchicalPipelineOptions()
    routed = hierarchical_options(h, {"ba_refine_focal_length": True, "num_workers": 2,
                                      "clustering_options.leaf_max_num_images": 8})
    assert routed == {"incremental_options.ba_refine_focal_length": True, "num_workers": 2,
                      "clustering_options.leaf_max_num_images": 8}
    set_options(h, routed, "pycolmap.HierarchicalPipelineOptions")
    assert h.incremental_options.ba_refine_focal_length is True


def test_a_mapper_without_callbacks_shows_it_is_alive(monkeypatch, capsys, tmp_path):
    """Global and hierarchical mapping report no progress of their own: the bar redraws its
    elapsed time while pycolmap runs, and stops doing so when the run ends."""
    import re
    import time

    from drkf_sfm.sfm import map_progress

    monkeypatch.setattr(map_progress, "HEARTBEAT_S", 0.05)

    def slow_mapper(database, images, work, options):
        time.sleep(0.6)
        return {0: "model"}

    models = map_progress.one_run("global", slow_mapper, tmp_path / "db", tmp_path, tmp_path, None)
    assert models == {0: "model"}
    err = capsys.readouterr().err
    redraws = re.findall(r"\[map\] global SfM:\s+0%", err)
    assert len(redraws) >= 4, err  # the first draw and several heartbeats
    assert "1/1" in err
    assert not [t for t in __import__("threading").enumerate() if t.name == "map-heartbeat"]


def test_focal_held_at_its_exif_prior_while_mapping(survey, tmp_path, monkeypatch):
    """With GPS priors and an EXIF focal on every camera the focal stays at the prior through
    incremental mapping (the lens refinement frees it later); without one it is refined."""
    import shutil

    import pycolmap

    from drkf_sfm.sfm import mapping, mapping_focal

    database = survey["out"] / "database.db"
    if not database.is_file():  # this test run alone
        reconstruct.run(survey["images"], survey["out"], **SETTINGS)
    with pycolmap.Database.open(str(database)) as db:
        prior = db.read_all_cameras()[0]
    assert prior.has_prior_focal_length and mapping.holds_focal(database, use_priors=True)
    assert not mapping.holds_focal(database, use_priors=False)
    notes: dict = {}
    held = mapping.run_mapping(database, survey["images"], tmp_path / "held" / "sparse" / "0",
                               hold_focal=True, notes=notes)
    # unbounded: on this small flat block the refined focal slides far (see the bound's test)
    monkeypatch.setattr(mapping_focal, "FOCAL_BOUND", (1e-3, 1e3))
    free = mapping.run_mapping(database, survey["images"], tmp_path / "free" / "sparse" / "0",
                               hold_focal=False)
    assert held.num_reg_images() == free.num_reg_images() == len(survey["truth"].names)
    f0 = prior.mean_focal_length()
    assert abs(held.cameras[prior.camera_id].mean_focal_length() - f0) < 1e-9
    assert abs(free.cameras[prior.camera_id].mean_focal_length() - f0) > 1e-3
    assert notes["mapping_focal"]["held"] is True
    # one camera without an EXIF focal (COLMAP's 1.2x guess) must be refined
    guess = tmp_path / "guess.db"
    shutil.copy(database, guess)
    with pycolmap.Database.open(str(guess)) as db:
        prior.has_prior_focal_length = False
        db.update_camera(prior)
    assert not mapping.holds_focal(guess, use_priors=True)


def test_a_degenerate_lens_trial_is_no_evidence_against_the_exif_focal(survey, tmp_path):
    """On this small flat block the OPENCV trial is degenerate (fx/fy far from 1): that must
    not count as a wrong EXIF focal. The focal, exact here, stays held; no second mapping
    (which once slid the focal to 0.58x)."""
    from drkf_sfm.sfm import exif

    database = survey["out"] / "database.db"
    if not database.is_file():  # this test run alone
        reconstruct.run(survey["images"], survey["out"], **SETTINGS)
    names = sorted(p.name for p in survey["images"].iterdir())
    gps = {n: exif.read_gps(survey["images"] / n) for n in names}
    rec = reconstruct.map_and_register(database, survey["images"], tmp_path / "out", gps,
                                       camera_model="auto", hold_focal=True)
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["mapping_focal"]["held"] is True and "first_try" not in report["mapping_focal"]
    assert "warning" not in report["camera_model"]
    ratio = report["focal_vs_prior"]["1"]["ratio"]
    assert abs(ratio - 1) < 0.1, report["focal_vs_prior"]
    assert rec.num_reg_images() == len(names)
    assert pose_errors(rec, survey["truth"])["position_rel_altitude"]["median"] < 0.01


@pytest.mark.parametrize("bound", [True, False])
def test_a_trusted_exif_focal_bounds_the_focal_while_mapping(survey, tmp_path, monkeypatch, bound):
    """Refined freely, this small flat block's focal slides to well under half its (true) EXIF
    value, depth trading against it; bounded, that pass is mapped again with the EXIF focal
    held, and the report says how far it ran."""
    import pycolmap

    from drkf_sfm.sfm import mapping, mapping_focal

    db = survey["out"] / "database.db"
    if not db.is_file():  # run alone: map once so that the database exists
        reconstruct.run(survey["images"], survey["out"], **SETTINGS)
    with pycolmap.Database.open(str(db)) as d:
        exif = d.read_all_cameras()[0].mean_focal_length()
    if not bound:
        monkeypatch.setattr(mapping_focal, "FOCAL_BOUND", (1e-3, 1e3))
    notes: dict = {}
    rec = mapping.run_mapping(db, survey["images"], tmp_path / "sparse" / "0", notes=notes,
                              rescue=False)
    focal = notes["mapping_focal"]
    assert focal["bound_x_exif"] == list(mapping_focal.FOCAL_BOUND)
    assert rec is not None and rec.num_reg_images() == len(survey["truth"].names)
    focals = [c.mean_focal_length() for c in rec.cameras.values()]
    if bound:
        assert focal["held"] is True and focal["ran_to_x_exif"] < 0.5, focal
        assert all(abs(f - exif) < 1e-6 * exif for f in focals), (focals, exif)
        err = pose_errors(rec, survey["truth"])
        assert err["position_rel_altitude"]["median"] < 0.03, err
    else:
        assert focal["held"] is False and "ran_to_x_exif" not in focal
        assert min(focals) < 0.5 * exif, (focals, exif)
