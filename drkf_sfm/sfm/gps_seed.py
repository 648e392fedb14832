"""GPS-seeded poses: orientations from the verified pairs, the frame and positions from GPS.

Each verified pair's relative pose (``estimate_two_view_geometry_pose``), rotation averaging
over the pair graph one connected part at a time (``run_rotation_averaging``), and each part's
unknown rotation from GPS (the directions between the cameras' GPS positions against the same
baselines seen by the relative poses: a robust Kabsch fit). The mapper is ``gps_seeded``.
"""

from __future__ import annotations

import logging
from typing import Any, Mapping

import numpy as np
import pycolmap

logger = logging.getLogger(__name__)

# A pair takes part with at least this many inliers (COLMAP's own minimum for a verified pair)
# and a geometry COLMAP found consistent with the cameras' calibration: an essential matrix or
# a homography. A pair that only a fundamental matrix explains (UNCALIBRATED) has no relative
# pose worth averaging: on a simulated survey in groups with the camera turned any way, 137 of
# its 139 pairs with a wrong relative rotation were UNCALIBRATED, and none of the 84 right ones.
MIN_INLIERS = 15
CALIBRATED_CONFIGS = ("CALIBRATED", "PLANAR", "PANORAMIC", "PLANAR_OR_PANORAMIC")
# A baseline direction agrees with the GPS frame within this angle (degrees): the relative
# translation of a near-nadir pair is well defined where its baseline is long against the
# GPS noise; short ones are down-weighted by their length.
FRAME_INLIER_DEG = 15.0
FRAME_TRIALS = 200
# A part whose GPS positions lie along one line (a group of shots along a strip) fixes no
# rotation about that line (spread across the line, RMS, under COLLINEAR_SIGMAS times the GPS
# horizontal sigma), and a small part's few baselines fix it poorly (a group of 4 shots at a
# strip's turn, GPS noise 1 m: 7.6 degrees off). So only the largest part, if not along a line,
# is oriented by its baselines alone; every other part also by the survey's viewing direction:
# the largest part's, if its cameras look within NADIR_DEG of one direction, else straight down.
COLLINEAR_SIGMAS = 1.0
DOWN = np.array([0.0, 0.0, -1.0])  # ENU
NADIR_DEG = 20.0
DEFAULT_SIGMA_H = 5.0
# A verified pair contradicts the seeded poses when its relative rotation is further than
# PAIR_ROTATION_DEG from the averaged rotations', or the direction it sees its partner in is
# further from the GPS baseline than FRAME_INLIER_DEG or three GPS sigmas across the baseline.
# Repetitive ground verifies false pairs between photos that share no ground (a simulated
# survey in groups: 9 calibrated pairs with 29-67 inliers, 103-149 m apart, joined a group to
# the wrong photos); their rotations can agree with each other, their baselines do not agree
# with GPS. A group oriented by false pairs makes its own true pairs contradict too, so the
# weakest go first: those with under WEAK_SHARE of the part's median inliers, else the weakest
# third; then the part is oriented again, at most PRUNE_ROUNDS times, and only while the
# contradicting pairs are under MAX_CONTRADICTING of a part's (more: the frame is doubtful).
PAIR_ROTATION_DEG = 5.0
PRUNE_ROUNDS = 8
MAX_CONTRADICTING = 0.5
WEAK_SHARE = 0.25


def _keypoints(db: pycolmap.Database, image_id: int) -> np.ndarray:
    return np.asarray(db.read_keypoints(image_id), np.float64)[:, :2]


def relative_poses(db: pycolmap.Database, min_inliers: int = MIN_INLIERS
                   ) -> dict[tuple[int, int], tuple[pycolmap.Rigid3d, int]]:
    """(image id 1, image id 2) -> (cam2_from_cam1, inliers) of every verified pair with at least
    ``min_inliers`` inliers and a calibrated geometry (``CALIBRATED_CONFIGS``) whose relative
    pose could be estimated."""
    cameras = {c.camera_id: c for c in db.read_all_cameras()}
    images = {im.image_id: im for im in db.read_all_images()}
    pair_ids, geoms = db.read_two_view_geometries()
    kps: dict[int, np.ndarray] = {}
    out = {}
    calibrated = {getattr(pycolmap.TwoViewGeometryConfiguration, c) for c in CALIBRATED_CONFIGS}
    for pair_id, geom in zip(pair_ids, geoms):
        if len(geom.inlier_matches) < min_inliers or geom.config not in calibrated:
            continue
        i1, i2 = pycolmap.pair_id_to_image_pair(pair_id)
        for i in (i1, i2):
            if i not in kps:
                kps[i] = _keypoints(db, i)
        c1, c2 = cameras[images[i1].camera_id], cameras[images[i2].camera_id]
        if geom.cam2_from_cam1 is None:
            if not pycolmap.estimate_two_view_geometry_pose(c1, kps[i1], c2, kps[i2], geom):
                continue
        if geom.cam2_from_cam1 is None:
            continue
        out[(i1, i2)] = (geom.cam2_from_cam1, len(geom.inlier_matches))
    return out


def _components(ids: list[int], edges) -> list[list[int]]:
    parent = {i: i for i in ids}

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in edges:
        parent[find(a)] = find(b)
    parts: dict[int, list[int]] = {}
    for i in ids:
        parts.setdefault(find(i), []).append(i)
    return sorted(parts.values(), key=len, reverse=True)


def average_rotations(rec: pycolmap.Reconstruction, rel: Mapping[tuple[int, int], Any],
                      part: list[int], priors: list[pycolmap.PosePrior]) -> dict[int, np.ndarray]:
    """World-from-nothing orientations of ``part``'s images: image id -> R (3x3, cam from an
    arbitrary frame of the part), by pycolmap's rotation averaging over its pairs."""
    members = set(part)
    graph = pycolmap.PoseGraph()
    for (i1, i2), (pose, n) in rel.items():
        if i1 in members and i2 in members:
            edge = graph.add_edge(i1, i2, pycolmap.PoseGraphEdge(pose))
            edge.num_matches = n
    work = pycolmap.Reconstruction(rec)
    options = pycolmap.RotationEstimatorOptions()
    options.random_seed = 0
    if not pycolmap.run_rotation_averaging(options, graph, work, priors):
        return {}
    out = {}
    for i in part:
        image = work.images[i]
        if image.has_pose:
            out[i] = image.cam_from_world().rotation.matrix()
    return out


def _kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """R minimising sum w |a - R b|^2 over rotations."""
    u, _, vt = np.linalg.svd((a * w[:, None]).T @ b)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def _frame_from_baselines(R: Mapping[int, np.ndarray], rel, centres: Mapping[int, np.ndarray],
                          view: np.ndarray | None = None, collinear: bool = False
                          ) -> tuple[np.ndarray | None, int, int]:
    """G with cam_from_world = R_i G: baselines seen by the relative poses (in the part's frame)
    against the GPS baselines; RANSAC over pairs of baselines, then a weighted fit to the
    inliers. Baselines along one line fix no rotation about it: then ``view`` (the world
    direction the part's cameras look in on average) fixes it, or nothing is placed. Returns
    (G or None, inliers, baselines)."""
    a, b, w = [], [], []
    for (i1, i2), (pose, _) in rel.items():
        if i1 not in R or i2 not in R or i1 not in centres or i2 not in centres:
            continue
        seen = _seen_baseline(pose, R[i1])
        if np.linalg.norm(seen) < 1e-9:
            continue
        g = centres[i2] - centres[i1]
        length = np.linalg.norm(g)
        if length < 1e-6:
            continue
        a.append(seen / np.linalg.norm(seen))
        b.append(g / length)
        w.append(length)
    if len(a) < (1 if collinear else 2):
        return None, 0, len(a)
    a, b, w = np.array(a), np.array(b), np.array(w)
    cos_in = np.cos(np.radians(FRAME_INLIER_DEG))
    rng = np.random.default_rng(0)
    best, best_score = None, -1.0
    if len(a) == 1:  # one baseline and the view direction: nothing to vote on
        best = np.ones(1, bool)
    for _ in range(FRAME_TRIALS if len(a) >= 2 else 0):
        s = rng.choice(len(a), 2, replace=False)
        if abs(b[s[0]] @ b[s[1]]) > 0.99:  # parallel baselines fix no rotation about them
            continue
        G = _kabsch(a[s], b[s], np.ones(2))
        inl = np.einsum("ij,ij->i", a, b @ G.T) > cos_in
        score = w[inl].sum()
        if score > best_score:
            best, best_score = inl, score
    if best is None or best.sum() < (1 if collinear else 2):
        return None, 0, len(a)
    a, b, w = a[best], b[best], w[best]
    if collinear:
        if view is None:
            return None, int(best.sum()), len(best)
        mean_axis = sum(Ri.T @ np.array([0.0, 0.0, 1.0]) for Ri in R.values())
        a = np.vstack([a, mean_axis / np.linalg.norm(mean_axis)])
        b = np.vstack([b, view])
        w = np.append(w, w.sum())
    return _kabsch(a, b, w), int(best.sum()), len(best)


def _seen_baseline(pose: pycolmap.Rigid3d, R1: np.ndarray) -> np.ndarray:
    """Camera 2's centre seen from camera 1 (``pose``: cam2_from_cam1), in the frame that
    camera 1's orientation ``R1`` (cam from frame) is relative to."""
    return R1.T @ (-pose.rotation.matrix().T @ np.asarray(pose.translation))


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)),
                                              -1.0, 1.0))))


def contradicting_pairs(R: Mapping[int, np.ndarray], G: np.ndarray | None, rel,
                        centres: Mapping[int, np.ndarray], sigma: float) -> set[tuple[int, int]]:
    """The pairs of ``rel`` among the oriented images ``R`` (cam from the part's frame; with
    cam_from_world = R_i G) that contradict them: a relative rotation over PAIR_ROTATION_DEG
    off, or (with ``G``) a baseline direction off the GPS baseline by more than
    FRAME_INLIER_DEG or three times ``sigma`` (GPS sigma of a position, m) across it."""
    bad = set()
    for (i1, i2), (pose, _) in rel.items():
        if i1 not in R or i2 not in R:
            continue
        if _angle_of(pose.rotation.matrix() @ (R[i2] @ R[i1].T).T) > PAIR_ROTATION_DEG:
            bad.add((i1, i2))
            continue
        if G is None or i1 not in centres or i2 not in centres:
            continue
        seen = G.T @ _seen_baseline(pose, R[i1])
        g = centres[i2] - centres[i1]
        length = float(np.linalg.norm(g))
        if np.linalg.norm(seen) < 1e-9 or length < 1e-6:
            continue
        tol = max(FRAME_INLIER_DEG, np.degrees(np.arctan2(3 * np.sqrt(2) * sigma, length)))
        if _angle(seen, g) > tol:
            bad.add((i1, i2))
    return bad


def _weakest(found: set[tuple[int, int]], rel, inside: list[tuple[int, int]]
             ) -> set[tuple[int, int]]:
    """The contradicting pairs to drop first (``WEAK_SHARE``)."""
    floor = WEAK_SHARE * float(np.median([rel[e][1] for e in inside]))
    weak = {e for e in found if rel[e][1] < floor}
    if weak:
        return weak
    ranked = sorted(found, key=lambda e: rel[e][1])
    return set(ranked[:max(1, len(ranked) // 3)])


def _angle_of(rotation: np.ndarray) -> float:
    """A rotation matrix's angle (degrees)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))))


def seed_poses(rec: pycolmap.Reconstruction, rel, centres: Mapping[int, np.ndarray],
               priors: list[pycolmap.PosePrior]) -> dict[str, Any]:
    """Set each image's pose in ``rec``: GPS centre, orientation averaged per connected part
    of the pair graph and turned into the GPS frame. The largest part's frame comes from its
    baselines; every other part's also from the survey's viewing direction (its baselines are
    few, or along a line), since nothing else ties it to the rest. The pairs that contradict
    the seeded poses (``contradicting_pairs``) are removed from ``rel`` (a dict, changed in
    place) and the parts seeded again without them. What was done, for the report."""
    sigmas = [np.sqrt(p.position_covariance[0, 0]) for p in priors if p.has_position_cov]
    sigma_h = float(np.median(sigmas)) if sigmas else DEFAULT_SIGMA_H
    dropped = 0
    for k in range(PRUNE_ROUNDS + 1):
        oriented, view = _orient(rec, rel, centres, priors, sigma_h)
        if k == PRUNE_ROUNDS:
            break
        bad = set()
        for part, R, G, _note in oriented:
            members = set(part)
            inside = [e for e in rel if e[0] in members and e[1] in members]
            found = contradicting_pairs(R, G, {e: rel[e] for e in inside}, centres, sigma_h)
            if found and len(found) < MAX_CONTRADICTING * len(inside):
                bad |= _weakest(found, rel, inside)
        if not bad:
            break
        logger.info("[map] gps-seeded: %d verified pair(s) contradict the seeded poses (repetitive "
                    "ground?); seeding again without them", len(bad))
        for e in bad:
            del rel[e]
        dropped += len(bad)
    placed = 0
    for part, R, G, note in oriented:
        if G is not None:
            placed += _place(rec, {i: Ri @ G for i, Ri in R.items()}, centres)
    out = {"parts": [o[3] for o in oriented], "placed": placed, "photos": len(rec.images),
           "pairs_contradicting": dropped}
    if view is not None:
        out["view"] = view.tolist()
    return out


def _orient(rec: pycolmap.Reconstruction, rel, centres: Mapping[int, np.ndarray],
            priors: list[pycolmap.PosePrior], sigma_h: float) -> tuple[list, np.ndarray | None]:
    """[(part, R, G or None, note)] for every connected part of 2+ photos, largest first, and
    the survey's viewing direction (``seed_poses``)."""
    ids = sorted(i for i in rec.images if i in centres)
    parts = [p for p in _components(ids, [e for e in rel if e[0] in centres and e[1] in centres])
             if len(p) >= 2]
    out, view = [], DOWN  # a drone survey looks down where nothing tells otherwise
    k = 0
    while k < len(parts):
        part = parts[k]
        R = average_rotations(rec, rel, part, priors)
        # rotation averaging keeps the best-connected photos; a group joined by one weak pair
        # is left without a pose: it becomes a part of its own
        rest = [i for i in part if i not in R]
        if rest and R:
            members = set(rest)
            parts += [p for p in _components(rest, [e for e in rel if e[0] in members
                                                    and e[1] in members]) if len(p) >= 2]
            part = sorted(R)
        line = _collinear(np.array([centres[i] for i in part]), sigma_h)
        note = {"photos": len(part), "oriented": len(R), "along_a_line": bool(line)}
        if k == 0 and not line:
            G, note["baselines_agreeing"], note["baselines"] = _frame_from_baselines(R, rel, centres)
            if G is not None:
                axes = [(Ri @ G).T @ np.array([0.0, 0.0, 1.0]) for Ri in R.values()]
                view = _survey_view(axes)
        else:
            G, note["baselines_agreeing"], note["baselines"] = (None, 0, 0) if view is None else \
                _frame_from_baselines(R, rel, centres, view, collinear=True)
            if G is not None:
                note["by_view_direction"] = sorted(R)
        note["placed"] = G is not None
        out.append((part, R, G, note))
        k += 1
    return out, view


def level_lines(rec: pycolmap.Reconstruction, seeded: Mapping[str, Any]) -> None:
    """Turn each part placed by the survey's view direction (its photos and the points only
    they see) about its centre so that its mean view is the survey's again: such a part shares
    no track with the rest, and its tilt is held only by a few GPS priors in bundle adjustment,
    which lets it drift (a group of 4 shots at a strip's turn: 7.6 degrees)."""
    if "view" not in seeded:
        return
    from .georef import _rotation_between

    view = np.asarray(seeded["view"])
    for note in seeded["parts"]:
        ids = [i for i in note.get("by_view_direction") or [] if rec.images[i].has_pose]
        if not ids:
            continue
        axes = [rec.images[i].cam_from_world().rotation.matrix().T @ np.array([0.0, 0.0, 1.0])
                for i in ids]
        mean = np.mean(axes, axis=0)
        turn = _rotation_between(mean / np.linalg.norm(mean), view)
        centre = np.mean([rec.images[i].projection_center() for i in ids], axis=0)
        members = set(ids)
        for i in ids:  # x' = turn (x - centre) + centre; cam_from_world' = cam_from_world turn^T
            pose = rec.images[i].cam_from_world()
            R = pose.rotation.matrix() @ turn.T
            C = turn @ (rec.images[i].projection_center() - centre) + centre
            rec.frames[rec.images[i].frame_id].rig_from_world = pycolmap.Rigid3d(
                pycolmap.Rotation3d(R), -R @ C)
        for point in rec.points3D.values():
            if all(el.image_id in members for el in point.track.elements):
                point.xyz = turn @ (point.xyz - centre) + centre


def _collinear(positions: np.ndarray, sigma_h: float) -> bool:
    """Whether ``positions`` (N, 3) spread across their main line by less than
    COLLINEAR_SIGMAS GPS sigmas (RMS)."""
    if len(positions) < 3:
        return True
    sv = np.linalg.svd(positions - positions.mean(0), compute_uv=False)
    return sv[1] / np.sqrt(len(positions)) < COLLINEAR_SIGMAS * sigma_h


def _survey_view(axes: list[np.ndarray]) -> np.ndarray | None:
    """The survey's viewing direction (world) when its placed cameras agree on it within
    NADIR_DEG (their median angle to the mean); None otherwise."""
    if len(axes) < 3:
        return None
    mean = np.mean(axes, axis=0)
    mean /= np.linalg.norm(mean)
    spread = np.degrees(np.arccos(np.clip([a @ mean for a in axes], -1, 1)))
    return mean if np.median(spread) < NADIR_DEG else None


def _place(rec: pycolmap.Reconstruction, poses: Mapping[int, np.ndarray],
           centres: Mapping[int, np.ndarray]) -> int:
    """Set the poses (cam from world rotations, GPS centres) and register the photos."""
    for i, Rw in poses.items():
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(Rw), -Rw @ centres[i])
        frame = rec.frames[rec.images[i].frame_id]
        frame.rig_from_world = pose  # trivial rigs: the camera is the rig
        rec.register_frame(frame.frame_id)
    return len(poses)
