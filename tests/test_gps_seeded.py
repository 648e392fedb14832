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
