"""The GPS-seeded mapper (sfm.gps_seeded): the frame of a part of the pair graph from GPS
baselines, and a survey whose pair graph falls into parts placed by GPS against its truth."""

from __future__ import annotations

import numpy as np
import pycolmap
from drkf_sfm.sfm import gps_seed
from drkf_sfm.sim.flight import rotation


def _random_rotation(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_the_frame_of_averaged_rotations_is_found_from_gps_baselines():
    """Rotations known up to one unknown rotation G (as rotation averaging gives them) and the
    relative poses of the pairs: G comes back from the GPS baselines, with noisy GPS and a
    few pairs whose relative translation is wrong."""
    rng = np.random.default_rng(0)
    n = 12
    centres = {i: np.array([30.0 * (i % 4), 25.0 * (i // 4), 100.0]) + rng.normal(0, 1.0, 3)
               for i in range(1, n + 1)}
    truth_C = {i: c.copy() for i, c in centres.items()}
    R_true = {i: rotation(rng.uniform(0, 360), 0.5, 0.5) for i in centres}
    G = _random_rotation(rng)
    R_avg = {i: R_true[i] @ G.T for i in centres}  # cam_from_world = R_avg G
    rel = {}
    for i in centres:
        for j in centres:
            if i < j and np.linalg.norm(truth_C[i] - truth_C[j]) < 45:
                R_rel = R_true[j] @ R_true[i].T
                t = -R_true[j] @ truth_C[j] - R_rel @ (-R_true[i] @ truth_C[i])
                t = t / np.linalg.norm(t)
                if (i + j) % 7 == 0:  # a wrong relative translation
                    t = -t
                rel[(i, j)] = (pycolmap.Rigid3d(pycolmap.Rotation3d(R_rel), t), 100)
    for i in centres:  # the GPS: truth plus 2 m noise
        centres[i] = truth_C[i] + rng.normal(0, 2.0, 3)
    G_est, inliers, baselines = gps_seed._frame_from_baselines(R_avg, rel, centres)
    assert baselines == len(rel) and inliers < baselines
    angle = np.degrees(np.arccos(np.clip((np.trace(G_est @ G.T) - 1) / 2, -1, 1)))
    assert angle < 2.0, angle


def test_too_few_baselines_place_nothing():
    R = {1: np.eye(3), 2: np.eye(3)}
    rel = {(1, 2): (pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), [1.0, 0, 0]), 50)}
    G, inliers, baselines = gps_seed._frame_from_baselines(R, rel, {1: np.zeros(3), 2: np.ones(3)})
    assert G is None and baselines == 1


def test_components_of_the_pair_graph():
    parts = gps_seed._components([1, 2, 3, 4, 5], [(1, 2), (2, 3), (4, 5)])
    assert parts == [[1, 2, 3], [4, 5]]


def _about_z(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_false_pairs_between_groups_are_found_and_the_weakest_dropped():
    """Repetitive ground: three false pairs join a group B to group A as if B were turned 90
    degrees and 120 m away, consistently with each other, so rotation averaging would orient B
    by them. Every pair they make contradict (theirs and B's own, whose baselines now point
    the wrong way) is found; the false ones, weaker, go first; A's pairs stay."""
    rng = np.random.default_rng(1)
    true_R = {i: rotation(rng.uniform(0, 360), 0.5, 0.5) for i in range(1, 11)}
    true_C = {i: np.array([25.0 * (i - 1), 0.0, 100.0]) for i in range(1, 7)}
    true_C.update({i: np.array([25.0 * (i - 7), 90.0, 100.0]) for i in range(7, 11)})
    turn = _about_z(90.0)
    seen_R = {i: (true_R[i] @ turn if i >= 7 else true_R[i]) for i in true_R}
    seen_C = {i: (true_C[i] + [0.0, 120.0, 0.0] if i >= 7 else true_C[i]) for i in true_C}

    def pose(i, j, R, C):
        R_rel = R[j] @ R[i].T
        t = -R[j] @ C[j] - R_rel @ (-R[i] @ C[i])
        return pycolmap.Rigid3d(pycolmap.Rotation3d(R_rel), t / np.linalg.norm(t))

    rel = {}
    for i in true_R:
        for j in true_R:
            if i < j and (i >= 7) == (j >= 7) and j - i <= 2:
                rel[(i, j)] = (pose(i, j, true_R, true_C), 1000)
    false = {(4, 7), (5, 8), (6, 9)}
    for i, j in false:
        rel[(i, j)] = (pose(i, j, seen_R, seen_C), 40)
    gps = {i: c + rng.normal(0, 1.0, 3) for i, c in true_C.items()}
    found = gps_seed.contradicting_pairs(seen_R, np.eye(3), rel, gps, 1.0)
    assert false <= found
    assert not any(i < 7 and j < 7 for i, j in found)  # A's own pairs agree
    assert any(i >= 7 and j >= 7 for i, j in found)  # B's own pairs, turned, contradict
    assert gps_seed._weakest(found, rel, list(rel)) == false
    # the truth contradicts nothing; a wrong relative rotation is found without the frame
    truth = {e: v for e, v in rel.items() if e not in false}
    assert not gps_seed.contradicting_pairs(true_R, np.eye(3), truth, gps, 1.0)
    bent = dict(truth)
    off = _about_z(8.0) @ truth[(1, 2)][0].rotation.matrix()  # 8 degrees: over the 5 allowed
    bent[(1, 2)] = (pycolmap.Rigid3d(pycolmap.Rotation3d(off), truth[(1, 2)][0].translation), 1000)
    assert gps_seed.contradicting_pairs(true_R, None, bent, gps, 1.0) == {(1, 2)}
