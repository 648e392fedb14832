"""The guided rematch (sfm.rematch) on a reconstructed simulated survey: the model's plane
predicts where verified matches land, the footprints name the overlapping pairs, and a pair
whose matches were lost gets them back from the model's windows."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pycolmap
import pytest

from drkf_sfm.sfm import reconstruct, rematch
from drkf_sfm.sim import SimConf, simulate

SURVEY = SimConf(photos=8, texture="procedural", seed=3, overlap=0.75, sidelap=0.6)
SETTINGS = dict(features="sift", max_keypoints=1024, resize_max=640, num_neighbors=7,
                camera_model="PINHOLE", device="cpu")


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    root = tmp_path_factory.mktemp("rematch")
    simulate(SURVEY, root / "survey", progress=False)
    out = root / "out"
    rec = reconstruct.run(root / "survey" / "images", out, **SETTINGS)
    assert rec is not None and rec.num_reg_images() == SURVEY.photos
    # the model in the database's frame (the exported one is geo-registered)
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    return {"rec": rec, "out": out, "root": root}


def _inliers(db, i1, i2) -> np.ndarray:
    if not db.exists_two_view_geometry(i1, i2):
        return np.zeros((0, 2), np.uint32)
    return db.read_two_view_geometry(i1, i2).inlier_matches


def test_the_plane_predicts_where_verified_matches_land(mapped):
    rec, out = mapped["rec"], mapped["out"]
    plane = rematch.ground_plane(rec)
    assert plane is not None and abs(np.linalg.norm(plane[0]) - 1) < 1e-9
    errors = []
    with pycolmap.Database.open(str(out / "database.db")) as db:
        by_name = {im.name: im.image_id for im in db.read_all_images()}
        ids = {i: by_name[rec.images[i].name] for i in rec.reg_image_ids()}
        for i1, i2, _ in rematch.overlapping_pairs(rec, plane, 0.3):
            m = _inliers(db, ids[i1], ids[i2])
            if len(m) < 30 or ids[i1] > ids[i2]:
                continue
            k1, k2 = db.read_keypoints(ids[i1])[:, :2], db.read_keypoints(ids[i2])[:, :2]
            H = rematch.plane_homography(rec, i1, i2, plane)
            p = np.c_[k1[m[:, 0]], np.ones(len(m))] @ H.T
            errors.append(np.median(np.linalg.norm(p[:, :2] / p[:, 2:] - k2[m[:, 1]], axis=1)))
    assert len(errors) >= 5
    # flat simulated ground: the plane's transfer is within the guided window
    assert np.median(errors) < 3.0, errors


def test_footprints_name_the_pairs_that_see_the_same_ground(mapped):
    rec = mapped["rec"]
    plane = rematch.ground_plane(rec)
    pairs = {(i, j): o for i, j, o in rematch.overlapping_pairs(rec, plane, 0.0)}
    shared = {}
    for p in rec.points3D.values():
        ids = sorted({el.image_id for el in p.track.elements})
        for a, i in enumerate(ids):
            for j in ids[a + 1:]:
                shared[(i, j)] = shared.get((i, j), 0) + 1
    strong = [k for k, n in shared.items() if n >= 50]
    assert strong and all(k in pairs for k in strong)
    # the most overlapping pairs share points; overlap is a share, most first
    top = list(pairs)[:3]
    assert all(shared.get(k, 0) > 0 for k in top)
    values = list(pairs.values())
    assert values == sorted(values, reverse=True) and 0 < values[0] <= 1


def test_in_plane_turn_and_the_powers_tried():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    a = math.radians(100)
    R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    H = K @ R @ np.linalg.inv(K)
    assert rematch.in_plane_turn(H, 640, 480) == pytest.approx(100, abs=1e-6)
    d = rematch._Descriptors.__new__(rematch._Descriptors)
    d.steerer = type("S", (), {"order": 8})()
    assert d.powers(100) == [2, 6] and d.powers(0) == [0]
    d.steerer = None
    assert d.powers(100) == [0]


def test_a_pair_whose_matches_were_lost_gets_them_back(mapped, tmp_path):
    rec, out = mapped["rec"], mapped["out"]
    db_path = tmp_path / "database.db"
    shutil.copyfile(out / "database.db", db_path)
    plane = rematch.ground_plane(rec)
    with pycolmap.Database.open(str(db_path)) as db:
        by_name = {im.name: im.image_id for im in db.read_all_images()}
        assert all(by_name[rec.images[i].name] == i for i in rec.reg_image_ids())
        i1, i2, _ = next(p for p in rematch.overlapping_pairs(rec, plane, 0.5)
                         if len(_inliers(db, *p[:2])) >= 150)
        before = _inliers(db, i1, i2)
        untouched = {(a, b): len(_inliers(db, a, b))
                     for a, b, _ in rematch.overlapping_pairs(rec, plane, 0.0)
                     if (a, b) != (i1, i2) and len(_inliers(db, a, b)) >= rematch.MAX_INLIERS}
        # the pair keeps 20 of its matches, as a weak survey's pair would
        db.delete_matches(i1, i2)
        db.write_matches(i1, i2, before[:20])
        db.delete_two_view_geometry(i1, i2)
        weak = pycolmap.TwoViewGeometry()
        weak.config = pycolmap.TwoViewGeometryConfiguration.DEGENERATE
        db.write_two_view_geometry(i1, i2, weak)
    guide = rematch.guide_for("mutual-nn", out / "features.h5")
    assert guide.steerer is None
    stats = rematch.rematch(rec, db_path, guide)
    assert stats["improved"] >= 1 and stats["tried"] <= stats["candidates"]
    with pycolmap.Database.open(str(db_path)) as db:
        after = _inliers(db, i1, i2)
        assert len(after) >= 0.8 * len(before), (len(after), len(before))
        # the same correspondences the free matching verified, found again
        assert len({tuple(m) for m in after} & {tuple(m) for m in before}) >= 0.6 * len(before)
        assert db.read_matches(i1, i2).shape[0] >= len(after)
        for (a, b), n in untouched.items():  # strong pairs are left as they were
            assert len(_inliers(db, a, b)) == n
