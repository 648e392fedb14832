"""Geometric verification on the 8-photo subset: our thread-pool ``verify`` gives pycolmap's own
geometries, shows progress, and its default trial count keeps the pairs and inliers that
hloc's 20,000 trials (the import's setting before) verify."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from drkf_sfm.sfm import database

from conftest import CALITERRA  # noqa: E402  (../shared beside the repository)

pytestmark = pytest.mark.skipif(not CALITERRA.is_dir(), reason="caliterra dataset not present")


def _geometries(path: Path) -> dict[int, tuple]:
    """pair id -> (config, inlier matches, E, F, H) of the pairs that kept >= 15 inliers."""
    with pycolmap.Database.open(str(path)) as db:
        ids, geoms = db.read_two_view_geometries()
    return {i: (int(g.config), g.inlier_matches.tobytes(),
                *(None if getattr(g, k) is None else np.asarray(getattr(g, k)).tobytes()
                  for k in "EFH"))
            for i, g in zip(ids, geoms) if len(g.inlier_matches) >= 15}


def _rows(path: Path, table: str) -> list[tuple]:
    with sqlite3.connect(path) as c:
        return c.execute(f"SELECT * FROM {table} ORDER BY pair_id").fetchall()


def _count(geometry: tuple) -> int:
    return len(geometry[1]) // 8      # (K, 2) uint32 inlier matches


def _pycolmap_verify(path: Path, **ransac) -> None:
    """What the import ran before: pycolmap's verifier over the matched pairs, seeded."""
    pycolmap.geometric_verification(
        str(path), verifier_options=pycolmap.GeometricVerifierOptions(num_threads=2),
        pairing_options=pycolmap.ExistingMatchedPairingOptions(),
        two_view_geometry_options=database.two_view_options(0, **ransac))


@pytest.fixture(scope="module")
def matched_db(caliterra_recon, tmp_path_factory) -> Path:
    """The subset's database with its matches but no verification."""
    path = tmp_path_factory.mktemp("verify") / "matched.db"
    shutil.copy(caliterra_recon["out"] / "database.db", path)
    with pycolmap.Database.open(str(path)) as db:
        db.clear_two_view_geometries()
    database.set_colmap_verbosity(False)
    return path


def test_verify_gives_pycolmaps_geometries_with_progress(matched_db, tmp_path, capfd):
    ours, theirs = tmp_path / "ours.db", tmp_path / "theirs.db"
    shutil.copy(matched_db, ours)
    rng = np.random.default_rng(0)
    with pycolmap.Database.open(str(ours)) as db:   # 10 pairs keep the test short
        pair_ids, matches = db.read_all_matches()
        for p in pair_ids[10:]:
            db.delete_matches(*pycolmap.pair_id_to_image_pair(p))
        # too few matches to try (degenerate), and random ones (degenerate, or a chance F)
        shuffled = np.c_[matches[1][:40, 0], rng.permutation(matches[1][:, 1])[:40]]
        for p, m in zip(pair_ids[:2], (matches[0][:10], shuffled)):
            i1, i2 = pycolmap.pair_id_to_image_pair(p)
            db.delete_matches(i1, i2)
            db.write_matches(i1, i2, np.ascontiguousarray(m, np.uint32))
    shutil.copy(ours, theirs)
    _pycolmap_verify(theirs)
    verified, inliers = database.verify(ours, num_threads=2)
    err = capfd.readouterr().err
    assert "verify" in err and "10/10" in err and "pair" in err
    # The verification tables hold the same rows, byte for byte.
    for table in ("two_view_geometries", "matches"):
        assert _rows(ours, table) == _rows(theirs, table)
    expected = _geometries(theirs)
    assert verified == len(expected) >= 8 and pair_ids[0] not in expected
    assert inliers == sum(_count(v) for v in expected.values())


def test_default_trials_keep_the_verified_pairs_and_inliers(matched_db, caliterra_recon, tmp_path):
    before = tmp_path / "before.db"
    shutil.copy(matched_db, before)
    with pycolmap.Database.open(str(before)) as db:   # every second pair: 20k trials are slow
        pair_ids, _ = db.read_all_matches()
        for p in pair_ids[1::2]:
            db.delete_matches(*pycolmap.pair_id_to_image_pair(p))
    _pycolmap_verify(before, max_num_trials=20000)
    old = {p: _count(v) for p, v in _geometries(before).items()}
    new = {p: _count(v) for p, v in _geometries(caliterra_recon["out"] / "database.db").items()
           if p in pair_ids[::2]}
    assert set(new) == set(old) and len(old) >= 10
    assert sum(new.values()) >= 0.97 * sum(old.values())
    assert all(new[p] >= 0.85 * old[p] for p in old)


def _lattice_pair(rng: np.random.Generator, n: int = 1500):
    """Keypoints on a JPEG-like 8 px lattice of a 640 x 480 photo, as a learned detector gives
    on featureless ground, and a camera for both photos."""
    grid = np.stack(np.meshgrid(np.arange(4.5, 640, 8), np.arange(4.5, 480, 8)), -1).reshape(-1, 2)
    p1 = grid[rng.choice(len(grid), n, replace=False)].astype(np.float64)
    p2 = grid[rng.choice(len(grid), n, replace=False)].astype(np.float64)
    camera = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.SIMPLE_RADIAL, 520.0, 640, 480)
    return camera, p1, p2


def test_matches_no_better_than_chance_are_told_apart():
    rng = np.random.default_rng(3)
    camera, p1, p2 = _lattice_pair(rng)
    tvg = database.two_view_options(0)
    noise = np.c_[np.arange(len(p1)), rng.permutation(len(p2))].astype(np.uint32)

    def judged(q2: np.ndarray) -> tuple[str, bool, int]:
        geom = pycolmap.estimate_two_view_geometry(camera, p1, camera, q2, noise, tvg)
        kind = database.strength(geom, len(noise), tvg)
        return kind, database.beats_chance(camera, p1, camera, q2, noise, geom, tvg, seed=1), \
            len(geom.inlier_matches)

    kind, beats, k = judged(p2)
    assert kind == "weak" and k >= tvg.min_num_inliers  # RANSAC alone verifies noise: the bug
    assert not beats
    # The same keypoints with a real motion (a shift of the ground) for 10 % of the matches
    # among the noise: weak, and beats chance.
    true = rng.choice(len(p1), len(p1) // 10, replace=False)
    q2 = p2.copy()
    q2[noise[true, 1]] = p1[true] + [37.0, -21.0] + rng.normal(0, 0.5, (len(true), 2))
    kind, beats, k = judged(q2)
    assert kind == "weak" and beats and k >= len(true)
    q2[noise[:, 1]] = p1 + [37.0, -21.0] + rng.normal(0, 0.5, p1.shape)
    assert judged(q2)[0] == "strong"


def test_a_pair_with_few_inliers_is_weak_whatever_their_share():
    """Ratio-tested matches are few, so chance inliers can be a large share of them (snow:
    38-66 inliers, up to 40 % of the matches): under CHANCE_STRONG_INLIERS a pair is weak, so
    tested against chance, and a real motion among its matches still passes the test."""
    rng = np.random.default_rng(5)
    camera, p1, p2 = _lattice_pair(rng, n=150)
    tvg = database.two_view_options(0)
    matches = np.c_[np.arange(len(p1)), rng.permutation(len(p2))].astype(np.uint32)
    true = rng.choice(len(p1), 60, replace=False)
    q2 = p2.copy()
    q2[matches[true, 1]] = p1[true] + [37.0, -21.0] + rng.normal(0, 0.5, (len(true), 2))
    geom = pycolmap.estimate_two_view_geometry(camera, p1, camera, q2, matches, tvg)
    k = len(geom.inlier_matches)
    assert database.CHANCE_TEST_BELOW * len(matches) <= k < database.CHANCE_STRONG_INLIERS
    assert database.strength(geom, len(matches), tvg) == "weak"  # by its share alone: strong
    assert database.beats_chance(camera, p1, camera, q2, matches, geom, tvg, seed=1)
