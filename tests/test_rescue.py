"""sfm.rescue: a photo the first mapping pass leaves out joins the model in the second pass;
a photo placed far from its GPS is left out."""

import json
import shutil

import numpy as np
import pycolmap
import pytest

from drkf_sfm.sfm import exif, mapping, reconstruct, rescue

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


@pytest.mark.parametrize("mapper", ["incremental", "hierarchical"])
def test_second_pass_registers_a_photo_with_few_matches(caliterra_recon, tmp_path, mapper):
    database = tmp_path / "database.db"
    shutil.copy(caliterra_recon["out"] / "database.db", database)
    starved = CALITERRA_SUBSET[-1]
    _starve(database, starved)

    first = mapping.run_mapping(database, caliterra_recon["images"], tmp_path / "a" / "sparse" / "0",
                                rescue=False, mapper=mapper)
    assert first is not None and first.num_reg_images() == len(CALITERRA_SUBSET) - 1
    assert starved not in {im.name for im in first.images.values() if im.has_pose}

    notes = {}
    # the incremental second pass takes the clusters' settings, not the clustering's
    options = ({"clustering_options.leaf_max_num_images": 500, "mapper.max_reg_trials": 6}
               if mapper == "hierarchical" else None)
    second = mapping.run_mapping(database, caliterra_recon["images"], tmp_path / "b" / "sparse" / "0",
                                 notes=notes, mapper=mapper, options=options)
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


def test_a_photo_placed_far_from_its_gps_is_left_out(caliterra_recon, tmp_path):
    # The real model, its GPS with one photo moved 3.3 km north: after the robust Sim3 that
    # photo sits thousands of metres from its GPS (as a photo placed on the wrong copy of a
    # repetitive scene does) and is de-registered, with its reason in the report.
    out = tmp_path / "out"
    shutil.copytree(caliterra_recon["out"], out, ignore=shutil.ignore_patterns(".lock"))
    images = caliterra_recon["images"]
    gps = {n: exif.read_gps(images / n) for n in CALITERRA_SUBSET}
    moved = CALITERRA_SUBSET[5]
    lat, lon, alt = gps[moved]
    gps[moved] = (lat + 0.03, lon, alt)
    observations = {im.name: im.num_points3D for im in caliterra_recon["rec"].images.values()}

    rec = reconstruct.map_and_register(out / "database.db", images, out, gps, skip_mapping=True)

    assert not rec.find_image_with_name(moved).has_pose
    assert rec.num_reg_images() == len(CALITERRA_SUBSET) - 1
    assert all(p.track.length() >= 2 and all(e.image_id != rec.find_image_with_name(moved).image_id
                                             for e in p.track.elements) for p in rec.points3D.values())
    kept = {im.name: im.num_points3D for im in rec.images.values() if im.has_pose}
    assert all(kept[n] > 0.8 * observations[n] for n in kept)  # the others keep their points
    report = json.loads((out / "report.json").read_text())
    assert report["registered"] == len(CALITERRA_SUBSET) - 1
    assert report["dropped_far_from_gps"][moved] > 3000
    assert report["left_out"][moved].startswith("misregistered: placed 3,")
    assert moved not in report["georegistration"]["per_image"]
    assert report["georegistration"]["residuals"]["horizontal_m"]["max"] < 20
    again = reconstruct.map_and_register(out / "database.db", images, out, gps, skip_mapping=True)
    assert again.num_reg_images() == len(CALITERRA_SUBSET) - 1  # a re-run keeps the record
    assert json.loads((out / "report.json").read_text())["dropped_far_from_gps"] == \
        report["dropped_far_from_gps"]
