"""The GPS-seeded mapper: camera positions from GPS, orientations from the verified pairs.

Incremental mapping registers a photo only when it shares enough matches with the model; a
survey flown in small groups that overlap weakly fragments into models that never join. Here
every photo with GPS and a calibrated verified pair is placed at once, all of it pycolmap's:

1. the poses seeded (``gps_seed``): orientations by rotation averaging over the pair graph,
   each connected part turned into the GPS frame, centres at GPS;
2. triangulated with those poses (``triangulate_points``) from the seeding's pairs only
   (``calibrated_copy``), then bundle-adjusted with the GPS position priors
   (``create_pose_prior_bundle_adjuster``), three rounds from loose thresholds to COLMAP's;
3. photos that see almost none of their neighbours' points (misoriented) left out;
4. with a ``rematch.Guide`` (the run's descriptors), the overlapping pairs that verified few
   inliers matched again inside the windows the model predicts (``rematch``), and the model
   triangulated and adjusted once more from them.

Parts that share no pair are placed relative to each other by GPS alone, as well as GPS can.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from . import rematch
from .gps_seed import level_lines, relative_poses, seed_poses

logger = logging.getLogger(__name__)

# Bundle adjustment rounds: triangulate at loose thresholds first (the GPS-seeded poses are a
# few metres and degrees off), then at COLMAP's.
LOOSE = {"triangulation.create_max_angle_error": 6.0,
         "triangulation.continue_max_angle_error": 6.0,
         "triangulation.merge_max_reproj_error": 12.0,
         "triangulation.complete_max_reproj_error": 12.0,
         "mapper.filter_max_reproj_error": 12.0}
ROUNDS = 3
# A photo seeded with a wrong orientation (a part of the pair graph joined by a false pair)
# sees almost none of its neighbours' points: fewer than this share of the median photo's
# observations (simulated groups survey: the misoriented 9-25 against a median of 550; the
# correct ones 283 or more). It is left out, for the incremental second pass to register by
# its own matches.
MIN_OBSERVATION_SHARE = 0.15


def calibrated_copy(database_path: Path, copy_path: Path,
                    keep: set[tuple[int, int]]) -> Path:
    """A copy of the database whose verified pairs are only ``keep``: triangulation reads its
    tracks from the database, and a false pair's inliers (the UNCALIBRATED pairs of a weak
    survey) would join unrelated points into one track that bundle adjustment then bends the
    model to fit."""
    import shutil

    copy_path.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(database_path, copy_path)
    with pycolmap.Database.open(str(copy_path)) as db:
        pair_ids, _ = db.read_two_view_geometries()
        for pair_id in pair_ids:
            i1, i2 = pycolmap.pair_id_to_image_pair(pair_id)
            if (i1, i2) not in keep:
                db.delete_two_view_geometry(i1, i2)
    return copy_path


def _empty_model(db: pycolmap.Database) -> pycolmap.Reconstruction:
    """A reconstruction holding the database's cameras, rigs, frames and images, no poses."""
    rec = pycolmap.Reconstruction()
    for cam in db.read_all_cameras():
        rec.add_camera(cam)
    for rig in db.read_all_rigs():
        rec.add_rig(rig)
    for frame in db.read_all_frames():
        rec.add_frame(frame)
    for image in db.read_all_images():
        rec.add_image(image)
    return rec


def _adjust(rec: pycolmap.Reconstruction, priors: list[pycolmap.PosePrior],
            refine_focal: bool) -> None:
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = refine_focal
    options.refine_extra_params = refine_focal
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.solver_options.function_tolerance = 1e-6
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    prior_options = pycolmap.PosePriorBundleAdjustmentOptions()
    pycolmap.create_pose_prior_bundle_adjuster(options, prior_options, config, priors, rec).solve()


def _triangulate(rec: pycolmap.Reconstruction, database_path: Path, image_dir: Path,
                 work: Path, loose: bool) -> pycolmap.Reconstruction:
    from .mapping import set_options

    options = pycolmap.IncrementalPipelineOptions()
    # COLMAP ignores tracks seen by two photos only; a group of two shots that overlaps the rest
    # at a corner would then keep only the few points a third photo sees (a simulated survey in
    # groups: 190-270 of 2,250 verified), too few to hold it, and be left out
    options.triangulation.ignore_two_view_tracks = False
    if loose:
        set_options(options, LOOSE)
    work.mkdir(parents=True, exist_ok=True)
    return pycolmap.triangulate_points(rec, str(database_path), str(image_dir), str(work),
                                       clear_points=True, options=options, refine_intrinsics=False)


CALIBRATED_DB = "calibrated.db"


def run(database_path: str | Path, image_dir: str | Path, work: str | Path,
        refine_focal: bool = True, notes: dict[str, Any] | None = None,
        guide: rematch.Guide | None = None) -> dict[int, pycolmap.Reconstruction]:
    """Map the database GPS-seeded (module docstring); ``{0: model}`` or ``{}`` when no photo
    could be placed (no GPS priors, or no part with two oriented photos). The database of
    its pairs is left in ``work/CALIBRATED_DB``, for a second pass over the same pairs."""
    database_path, image_dir, work = Path(database_path), Path(image_dir), Path(work)
    with pycolmap.Database.open(str(database_path)) as db:
        priors = [p for p in db.read_all_pose_priors() if p.has_position]
        rel = relative_poses(db)
        rec = _empty_model(db)
    cartesian = [p for p in priors if p.coordinate_system == pycolmap.PosePriorCoordinateSystem.CARTESIAN]
    if not cartesian:
        logger.warning("[map] gps-seeded: the database has no GPS priors in a metric frame")
        return {}
    centres = {}
    for p in cartesian:
        data = p.corr_data_id
        for image in rec.images.values():  # priors are attached to an image's data id
            if image.image_id == data.id and image.camera_id == data.sensor_id.id:
                centres[image.image_id] = np.asarray(p.position, np.float64)
    seeded = seed_poses(rec, rel, centres, cartesian)
    logger.info("[map] gps-seeded: %d of %d photos placed from GPS and %d verified pairs",
                seeded["placed"], seeded["photos"], len(rel))
    if notes is not None:
        notes["gps_seeded"] = {**seeded, "pairs": len(rel)}
    if seeded["placed"] < 2:
        return {}
    database_path = calibrated_copy(database_path, work / CALIBRATED_DB, set(rel))
    left_out: set[str] = set()
    for k in range(ROUNDS):
        rec = _triangulate(rec, database_path, image_dir, work / f"round{k}", loose=k == 0)
        _adjust(rec, cartesian, refine_focal and k > 0)
        level_lines(rec, seeded)
        if k == ROUNDS - 1:  # the model must have converged before a photo is judged by it
            left_out |= _leave_out_unseen(rec)
        logger.info("[map] gps-seeded round %d: %d photos, %d points, %.3f px", k + 1,
                    rec.num_reg_images(), rec.num_points3D(), rec.compute_mean_reprojection_error())
    if guide is not None:
        found = rematch.rematch(rec, database_path, guide)
        if notes is not None:
            notes["gps_seeded"]["rematch"] = found
    rec = _triangulate(rec, database_path, image_dir, work / "final", loose=False)
    _adjust(rec, cartesian, refine_focal)
    level_lines(rec, seeded)
    left_out |= _leave_out_unseen(rec)
    if notes is not None:
        notes["gps_seeded"]["left_out"] = sorted(left_out)
    if rec.num_reg_images() < 2:
        return {}
    return {0: rec}


def _leave_out_unseen(rec: pycolmap.Reconstruction) -> set[str]:
    """Deregister the photos that see fewer than MIN_OBSERVATION_SHARE of the median photo's
    points (none: every photo that sees a point); their names."""
    seen = {i: rec.images[i].num_points3D for i in rec.reg_image_ids()}
    if not seen:
        return set()
    floor = max(1, MIN_OBSERVATION_SHARE * float(np.median(list(seen.values()))))
    out = set()
    for i, n in seen.items():
        if n < floor:
            out.add(rec.images[i].name)
            rec.deregister_frame(rec.images[i].frame_id)
    if out:
        logger.info("[map] gps-seeded: %d photo(s) left out, seeing too few points: %s",
                    len(out), ", ".join(sorted(out)[:5]))
    return out
