"""sfm.rescue: a photo the first mapping pass leaves out joins the model in the second pass."""

import shutil

import numpy as np
import pycolmap

from drkf_sfm.sfm import mapping, rescue

from conftest import CALITERRA_SUBSET


def _starve(database, name: str, keep_pairs: int = 3, keep_matches: int = 14) -> None:
    """Leave ``name`` with ``keep_pairs`` verified pairs of ``keep_matches`` inliers each:
    below COLMAP's default of 15 matches per pair, above the relaxed 10."""
    rng = np.random.default_rng(0)
    with pycolmap.Database.open(str(database)) as db:
        target = db.read_image_with_name(name).image_id
        pairs, geoms = db.read_two_view_geometries()
        mine = [(int(p), g) for p, g in zip(pairs, geoms)
                if target in pycolmap.pair_id_to_image_pair(int(p))]
        mine.sort(key=lambda pg: -len(pg[1].inlier_matches))
        for k, (pair, geom) in enumerate(mine):
            i1, i2 = pycolmap.pair_id_to_image_pair(pair)
            if k < keep_pairs:
                m = geom.inlier_matches
                geom.inlier_matches = m[rng.choice(len(m), keep_matches, replace=False)]
                db.update_two_view_geometry(i1, i2, geom)
            else:
                db.delete_two_view_geometry(i1, i2)


def test_second_pass_registers_a_photo_with_few_matches(caliterra_recon, tmp_path):
    database = tmp_path / "database.db"
    shutil.copy(caliterra_recon["out"] / "database.db", database)
    starved = CALITERRA_SUBSET[-1]
    _starve(database, starved)

    first = mapping.run_mapping(database, caliterra_recon["images"], tmp_path / "a" / "sparse" / "0",
                                rescue=False)
    assert first is not None and first.num_reg_images() == len(CALITERRA_SUBSET) - 1
    assert starved not in {im.name for im in first.images.values() if im.has_pose}

    notes = {}
    second = mapping.run_mapping(database, caliterra_recon["images"], tmp_path / "b" / "sparse" / "0",
                                 notes=notes)
    assert {im.name for im in second.images.values() if im.has_pose} == set(CALITERRA_SUBSET)
    decision = notes["rescue"]
    assert decision["kept"] == "second", decision
    assert decision["first"]["registered"] == len(CALITERRA_SUBSET) - 1
    assert decision["second"]["reprojection_error_px"] <= (
        decision["first"]["reprojection_error_px"] * rescue.MAX_ERROR_RISE)
    # the kept model is what was written
    assert pycolmap.Reconstruction(str(tmp_path / "b" / "sparse" / "0")).num_reg_images() == len(CALITERRA_SUBSET)


def test_no_second_pass_when_every_photo_registered(caliterra_recon, tmp_path):
    notes = {}
    rec = mapping.run_mapping(caliterra_recon["out"] / "database.db", caliterra_recon["images"],
                              tmp_path / "sparse" / "0", notes=notes)
    assert rec.num_reg_images() == len(CALITERRA_SUBSET)
    assert "rescue" not in notes


def test_no_initial_pair_is_retried_with_a_relaxed_one(caliterra_recon, tmp_path, monkeypatch):
    # An initial pair that no real pair can meet even after COLMAP's own two halvings (360 ->
    # 90 degrees of triangulation) makes the first pass build nothing, as a few close photos of
    # one spot do at COLMAP's 16 -> 4 degrees.
    monkeypatch.setattr(mapping, "DEFAULT_INCREMENTAL",
                        {**mapping.DEFAULT_INCREMENTAL, "mapper.init_min_tri_angle": 360.0})
    database = caliterra_recon["out"] / "database.db"
    assert mapping.run_mapping(database, caliterra_recon["images"], tmp_path / "a" / "sparse" / "0",
                               rescue=False) is None
    notes = {}
    rec = mapping.run_mapping(database, caliterra_recon["images"], tmp_path / "b" / "sparse" / "0",
                              notes=notes)
    assert rec is not None and rec.num_reg_images() == len(CALITERRA_SUBSET)
    assert notes["rescue"]["kept"] == "relaxed initial pair", notes
    assert notes["rescue"]["relaxed"] == rescue.RELAXED_INIT
