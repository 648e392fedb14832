"""The COLMAP import: features.h5 + matches.h5 (ours or hloc's) -> a verified COLMAP database.

Cameras get their focal prior from EXIF (rescaled for resized photos, see ``exif``), images
get their keypoints shifted into COLMAP's pixel convention, matches are geometrically
verified by pycolmap, and each image with GPS gets a position prior in the local ENU frame of
``georef`` with a stated covariance.
"""

from __future__ import annotations

import logging
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import MappingProxyType
from typing import Mapping, Sequence

import numpy as np
import pycolmap
from tqdm import tqdm

from ..errors import UserError
from ..executor import cpu_count
from ..features import h5io
from ..matching.pairs import read_pairs
from . import exif, georef
from .survey import Survey

logger = logging.getLogger(__name__)

CAMERA_MODES = ("per-camera", "single", "per-image")
# Brown-Conrady (k1, k2, p1, p2, separate fx/fy), the lens model drone photogrammetry uses
# (OpenSfM/ODM "brown"): on caliterra's mapped model a bundle adjustment with it lowers the
# mean reprojection error from 1.016 to 0.965 px (SIMPLE_RADIAL), on seneca from 0.753 to 0.744;
# the decentring terms are what SIMPLE_RADIAL lacks. Refined from zero like COLMAP's own.
DEFAULT_CAMERA_MODEL = "OPENCV"
CAMERA_MODELS = ("OPENCV", "SIMPLE_RADIAL", "RADIAL", "PINHOLE", "SIMPLE_PINHOLE",
                 "FULL_OPENCV", "OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE")

# Default GPS standard deviations (metres). Consumer drone GPS is good to a few metres
# horizontally, but caliterra's camera centres sit ~12 m (median) from EXIF after any
# similarity fit, and its EXIF altitude climbs ~100 m through the flight: the vertical prior
# must be much weaker than the horizontal one so that it fixes the gauge without bending the
# model. The mapper uses a robust (Cauchy) loss on top, so outliers beyond ~3 sigma fade out.
DEFAULT_GPS_STD = (5.0, 20.0)

# hloc's convention puts the top-left pixel centre at (0, 0); COLMAP's at (0.5, 0.5).
PIXEL_SHIFT = 0.5


def set_colmap_verbosity(verbose: bool) -> None:
    """COLMAP's glog: INFO when verbose, errors only otherwise; never write hidden log files."""
    pycolmap.logging.logtostderr = True
    pycolmap.logging.minloglevel = 0 if verbose else 2


def _group_cameras(priors: Mapping[str, exif.CameraPrior], camera_mode: str
                   ) -> dict[str, int]:
    """Image name -> camera group index (0-based), in name order."""
    groups: dict[object, int] = {}
    out = {}
    for name in sorted(priors):
        p = priors[name]
        if camera_mode == "single":
            key: object = 0
        elif camera_mode == "per-image":
            key = name
        else:
            # Same body and size; the focal is part of the key so that a zoom change between
            # photos does not force two different lenses into one set of intrinsics.
            key = (*p.key, round(p.focal))
        out[name] = groups.setdefault(key, len(groups))
    return out


def import_features(image_dir: str | Path, database_path: str | Path,
                    feature_path: str | Path, match_path: str | Path,
                    pairs_path: str | Path, camera_mode: str = "per-camera",
                    gps_std: tuple[float, float] | None = DEFAULT_GPS_STD,
                    camera_model: str = DEFAULT_CAMERA_MODEL,
                    gps: Mapping[str, georef.LLA | None] | None = None,
                    survey: "Survey | None" = None,
                    min_match_score: float | None = None,
                    num_threads: int | None = None, verbose: bool = False) -> Path:
    """Build a new COLMAP database from feature/match files and verify the matches.

    Args:
        image_dir: folder of the photos (for EXIF and image sizes).
        database_path: the database to create; an existing file is replaced.
        feature_path, match_path: features.h5 / matches.h5, ours or hloc's.
        pairs_path: the pairs to import (one ``name1 name2`` per line).
        camera_mode: ``per-camera`` (one camera per make/model/size/focal), ``single``
            or ``per-image``.
        camera_model: a COLMAP camera model of ``CAMERA_MODELS``; distortion starts at zero.
        gps_std: (horizontal, vertical) GPS standard deviation in metres for the pose
            priors; None writes no priors.
        gps: GPS (lat, lon, alt) per image name; from ``survey`` or EXIF when None.
        survey: the run's ``Survey`` (EXIF read once); read from the photos when None.
        min_match_score: drop matches whose score is not above this.
    Returns:
        ``database_path``.
    """
    if camera_mode not in CAMERA_MODES:
        raise UserError(f"camera mode must be one of {', '.join(CAMERA_MODES)}, "
                        f"not {camera_mode!r}")
    if camera_model not in CAMERA_MODELS:
        raise UserError(f"camera model must be one of {', '.join(CAMERA_MODELS)}, "
                        f"not {camera_model!r}")
    image_dir, database_path = Path(image_dir), Path(database_path)
    for p in (feature_path, match_path, pairs_path):
        if not Path(p).is_file():
            raise UserError(f"{p} does not exist")
    set_colmap_verbosity(verbose)
    names = sorted(h5io.list_names(feature_path))
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise UserError(f"{len(missing)} images of {feature_path} are not in {image_dir} "
                        f"(e.g. {missing[0]})")
    if not names:
        raise UserError(f"{feature_path} holds no features")

    if survey is None:
        survey = Survey.load(image_dir, names)
    priors = _check_sizes(survey.subset([n for n in names if n in survey.photos]).camera_priors(),
                          feature_path)
    names = [n for n in names if n in priors]
    if not names:
        raise UserError(f"none of the images of {feature_path} can be imported")
    group = _group_cameras(priors, camera_mode)
    if gps is None:
        gps = survey.gps
    origin = georef.enu_origin({n: gps.get(n) for n in names})
    gps_enu = georef.to_enu({n: gps.get(n) for n in names}, origin) if origin else {}

    database_path.parent.mkdir(parents=True, exist_ok=True)
    database_path.unlink(missing_ok=True)
    ids: dict[str, int] = {}
    with pycolmap.Database.open(str(database_path)) as db, pycolmap.DatabaseTransaction(db):
        cameras: dict[int, pycolmap.Camera] = {}
        rigs: dict[int, int] = {}
        for name in names:
            g = group[name]
            if g not in cameras:
                members = [priors[n].focal for n in names if group[n] == g]
                p = priors[name]
                cam = pycolmap.Camera.create_from_model_name(
                    0, camera_model, float(np.median(members)), p.width, p.height)
                cam.has_prior_focal_length = p.has_prior_focal
                cam.camera_id = db.write_camera(cam)
                cameras[g] = cam
                rig = pycolmap.Rig()
                rig.add_ref_sensor(cam.sensor_id)
                rigs[g] = db.write_rig(rig)
            cam = cameras[g]
            if (priors[name].width, priors[name].height) != (cam.width, cam.height):
                raise UserError(f"camera mode {camera_mode!r} puts {name} "
                                f"({priors[name].width}x{priors[name].height}) with photos "
                                f"of another size; use --camera-mode per-camera")
            image_id = db.write_image(pycolmap.Image(name=name, camera_id=cam.camera_id))
            ids[name] = image_id
            frame = pycolmap.Frame(rig_id=rigs[g])
            frame.add_data_id(pycolmap.data_t(cam.sensor_id, image_id))
            db.write_frame(frame)

            kp = h5io.read_features(feature_path, name)["keypoints"]
            db.write_keypoints(image_id, np.ascontiguousarray(kp[:, :2], np.float32)
                               + np.float32(PIXEL_SHIFT))

            if gps_std is not None and name in gps_enu:
                h, v = gps_std
                db.write_pose_prior(pycolmap.PosePrior(
                    corr_data_id=pycolmap.data_t(cam.sensor_id, image_id),
                    position=gps_enu[name],
                    position_covariance=np.diag([h * h, h * h, v * v]),
                    coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN))

        pairs = _unique_pairs(read_pairs(pairs_path), set(names))
        skipped: Counter[str] = Counter()
        for a, b in tqdm(pairs, desc="import matches", disable=not pairs, leave=False):
            try:
                m, scores = h5io.read_matches(match_path, a, b)
            except KeyError:
                skipped["not in matches file"] += 1
                continue
            m = np.asarray(m, dtype=np.int64).reshape(-1, 2)
            if min_match_score is not None:
                m = m[np.asarray(scores) > min_match_score]
            m = m[(m >= 0).all(axis=1)]
            if len(m) == 0:
                skipped["no matches"] += 1
                continue
            db.write_matches(ids[a], ids[b], m.astype(np.uint32))
        if skipped:
            logger.info("Import: skipped pairs: %s",
                        ", ".join(f"{n} {why}" for why, n in skipped.items()))
        num_matched = db.num_matched_image_pairs()
        logger.info("Import: %d images, %d cameras, %d matched pairs, %d pose priors",
                    len(names), len(cameras), num_matched, db.num_pose_priors())

    if num_matched:
        verify(database_path, num_threads=num_threads)
    return database_path


def _check_sizes(priors: Mapping[str, exif.CameraPrior], feature_path: str | Path
                 ) -> dict[str, exif.CameraPrior]:
    """The camera priors of the images whose COLMAP size is the size features were made at.

    Extraction and COLMAP both use the raw (EXIF-orientation-ignored) pixel grid; an image
    that pycolmap reads with another size (e.g. a file replaced after extraction) is left out
    with a warning rather than imported with misplaced keypoints.
    """
    out: dict[str, exif.CameraPrior] = {}
    with h5io.open_input(Path(feature_path)) as f:
        for n, p in priors.items():
            size = f[n]["image_size"][()] if "image_size" in f[n] else None
            if size is not None and (p.width, p.height) != (int(size[0]), int(size[1])):
                logger.warning("warning: skipping %s: COLMAP reads it as %dx%d but its features "
                               "were extracted at %dx%d (file changed? re-run extract with "
                               "--overwrite)", n, p.width, p.height, int(size[0]), int(size[1]))
                continue
            out[n] = p
    return out


def _unique_pairs(pairs: Sequence[tuple[str, str]], names: set[str]) -> list[tuple[str, str]]:
    """Drop self pairs, reversed duplicates and pairs naming images without features."""
    seen, out, unknown = set(), [], 0
    clash = h5io.key_collisions(names)  # their matches.h5 groups belong to another image
    for a, b in pairs:
        if a == b or a in clash or b in clash:
            continue
        if a not in names or b not in names:
            unknown += 1
            continue
        key = (a, b) if a < b else (b, a)
        if key not in seen:
            seen.add(key)
            out.append((a, b))
    if unknown:
        logger.warning("Import: %d pairs name images that have no features; skipped.", unknown)
    return out


# RANSAC for mutual-NN matches of learned features (inlier ratios of 10-80%, so the trial cap,
# not the confidence, ends many pairs). LO-RANSAC finds a pair's model early; hloc's 20,000
# trials mostly re-confirm it, at four times the cost of the 5,000 here, for a few percent
# more inliers on the weakest pairs. A pair that reaches 99.9 % confidence stops there, not at
# three times that trial count (pycolmap's margin): the same models, caliterra's verification
# 28 % faster (see the verification tables in docs/results.md).
VERIFY_OPTIONS = MappingProxyType({"max_num_trials": 5000, "min_inlier_ratio": 0.1,
                                   "confidence": 0.999, "dyn_num_trials_multiplier": 1.0})


# Photos whose pairs are no better than chance: learned detectors always return their
# keypoints, so on featureless ground (snow, water) they sit on the JPEG block grid and their
# mutual-NN matches are noise, yet an F fitted to 1,200 such matches keeps 70-90 "inliers" at
# 4 px (the lattice lines up with epipolar lines), well above min_num_inliers, and the mapper
# then spends its whole time limit trying them as initial pairs. So the weak pairs (inliers
# under CHANCE_TEST_BELOW of the matches) of a photo that has no strong pair are verified again
# with their matches shuffled (the same keypoints, the correspondence destroyed, a seeded
# permutation) and kept only with CHANCE_MARGIN times the inliers the shuffled matches get (an
# a-contrario test, as AC-RANSAC's; docs/robustness.md). A photo with a strong pair keeps its
# weak pairs as COLMAP verifies them: on a real survey many weak pairs carry a few dozen true
# matches among chance ones, and the mapper places the photo by its strong pairs anyway.
# A strong pair also needs CHANCE_STRONG_INLIERS: ratio-tested matches are few, so a chance
# pair's share of inliers can pass 0.2 (snow, steered at ratio 0.85: 38-66 inliers, up to 40 %
# of the matches), while a real photo's best pair has hundreds (172-2,048 on the shared and
# simulated surveys).
CHANCE_TEST_BELOW = 0.2    # inliers / matches under which a pair is weak
CHANCE_STRONG_INLIERS = 100  # inliers under which a pair is weak, whatever their share
CHANCE_MARGIN = 1.5        # a tested pair is kept with this many times the shuffled matches' inliers
CHANCE_TRIALS = 1000       # RANSAC trials of the shuffled estimate
# what decides the verified geometries besides the matches (the import stage's key)
VERIFICATION = MappingProxyType({**VERIFY_OPTIONS, "chance": (CHANCE_TEST_BELOW, CHANCE_STRONG_INLIERS,
                                                              CHANCE_MARGIN, CHANCE_TRIALS)})


def chance_inliers(camera1, points1: np.ndarray, camera2, points2: np.ndarray, matches: np.ndarray,
                   tvg: pycolmap.TwoViewGeometryOptions, seed: int) -> int:
    """Inliers that ``matches`` would have with their correspondence shuffled: the number that
    chance alone gives these keypoints (seeded, so repeatable)."""
    rng = np.random.default_rng(seed)
    shuffled = np.array(matches, np.uint32)
    shuffled[:, 1] = rng.choice(len(points2), len(matches), replace=len(points2) < len(matches))
    null = pycolmap.TwoViewGeometryOptions(tvg.todict())
    null.ransac.max_num_trials = min(CHANCE_TRIALS, tvg.ransac.max_num_trials)
    geom = pycolmap.estimate_two_view_geometry(camera1, points1, camera2, points2, shuffled, null)
    return len(geom.inlier_matches)


def strength(geom, num_matches: int, tvg: pycolmap.TwoViewGeometryOptions) -> str:
    """``"none"`` (fewer inliers than ``min_num_inliers``), ``"weak"`` or ``"strong"``."""
    k = 0 if geom is None else len(geom.inlier_matches)
    if k < tvg.min_num_inliers:
        return "none"
    weak = k < CHANCE_TEST_BELOW * num_matches or k < CHANCE_STRONG_INLIERS
    return "weak" if weak else "strong"


def beats_chance(camera1, points1: np.ndarray, camera2, points2: np.ndarray, matches: np.ndarray,
                 geom, tvg: pycolmap.TwoViewGeometryOptions, seed: int = 0) -> bool:
    """Whether a pair's verified inliers are at least ``CHANCE_MARGIN`` times what its matches
    shuffled get."""
    chance = chance_inliers(camera1, points1, camera2, points2, matches, tvg, seed)
    return len(geom.inlier_matches) >= CHANCE_MARGIN * chance


def two_view_options(random_seed: int = 0, **ransac: float) -> pycolmap.TwoViewGeometryOptions:
    """pycolmap's two-view options with ``VERIFY_OPTIONS`` updated by ``ransac`` (RANSACOptions
    fields, e.g. ``max_num_trials=5000``)."""
    tvg = pycolmap.TwoViewGeometryOptions()
    tvg.ransac.random_seed = random_seed
    for key, value in {**VERIFY_OPTIONS, **ransac}.items():
        if not hasattr(tvg.ransac, key):
            raise UserError(f"unknown RANSAC option {key!r}")
        setattr(tvg.ransac, key, type(getattr(tvg.ransac, key))(value))
    return tvg


def verify(database_path: str | Path, num_threads: int | None = None, random_seed: int = 0,
           progress: bool = True, **ransac: float) -> tuple[int, int]:
    """Geometric verification (pycolmap's RANSAC for E/F/H) of every matched pair.

    The same per-pair estimate as ``pycolmap.geometric_verification`` (seeded, so the same
    result), run from a thread pool of ``num_threads`` (default: all cores) so that progress
    can be shown: a bar with pairs verified and the time left. Each unordered pair is verified
    once (the database holds one row per pair). Then the weak pairs of photos with no strong
    pair are tested against chance (``beats_chance``) and the failing ones written as
    degenerate, so the geometries are held in memory until every pair is verified. Returns
    (verified pairs, inlier matches).
    """
    tvg = two_view_options(random_seed, **ransac)
    threads = num_threads or cpu_count()
    with pycolmap.Database.open(str(database_path)) as db:
        images = {im.image_id: im for im in db.read_all_images()}
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        points = {i: np.asarray(db.read_keypoints(i)[:, :2], np.float64) for i in images}
        pair_ids, all_matches = db.read_all_matches()
    jobs = [(*pycolmap.pair_id_to_image_pair(p), m) for p, m in zip(pair_ids, all_matches)]

    def operands(i1: int, i2: int, m: np.ndarray) -> tuple:
        """camera1, points1, camera2, points2, matches: what both estimates take."""
        return (cameras[images[i1].camera_id], points[i1], cameras[images[i2].camera_id],
                points[i2], np.ascontiguousarray(m, np.uint32))

    def estimate(job):
        if len(job[2]) < tvg.min_num_inliers:
            return None
        return pycolmap.estimate_two_view_geometry(*operands(*job), tvg)

    def tested(job_geom) -> bool:
        (i1, i2, m), geom = job_geom
        return beats_chance(*operands(i1, i2, m), geom, tvg,
                            seed=random_seed + pycolmap.image_pair_to_pair_id(i1, i2))

    bar = dict(unit="pair", disable=not progress or not jobs)
    with ThreadPoolExecutor(threads) as pool:
        try:
            geoms = list(tqdm(pool.map(estimate, jobs), total=len(jobs), desc="verify", **bar))
            kinds = [strength(g, len(m), tvg) for (_, _, m), g in zip(jobs, geoms)]
            strong = {i for (i1, i2, _), k in zip(jobs, kinds) if k == "strong" for i in (i1, i2)}
            suspects = [n for n, ((i1, i2, _), k) in enumerate(zip(jobs, kinds))
                        if k == "weak" and not {i1, i2} <= strong]
            passed = list(tqdm(pool.map(tested, [(jobs[n], geoms[n]) for n in suspects]),
                               total=len(suspects), desc="verify: photos with no strong pair", **bar)) \
                if suspects else []
        except BaseException:  # Ctrl-C: drop the queued pairs, let the running ones end
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    chance = {n for n, ok in zip(suspects, passed) if not ok}
    verified = inliers = 0
    with pycolmap.Database.open(str(database_path)) as db, pycolmap.DatabaseTransaction(db):
        for n, ((i1, i2, _), geom) in enumerate(zip(jobs, geoms)):
            # As COLMAP's verifier: too few matches or inliers make a degenerate pair; so do
            # no more inliers than chance gives
            if kinds[n] == "none" or n in chance:
                geom = pycolmap.TwoViewGeometry()
                geom.config = pycolmap.TwoViewGeometryConfiguration.DEGENERATE
            else:
                verified += 1
                inliers += len(geom.inlier_matches)
            db.write_two_view_geometry(i1, i2, geom)
    logger.info("Verification: %d of %d pairs verified, %d inlier matches, %d weak pair(s) of photos "
                "with no strong pair tested against chance (%d threads)", verified, len(jobs), inliers,
                len(suspects), threads)
    if chance:
        logger.warning("Verification: %d pair(s) left out: no more inliers than their matches "
                       "shuffled, and their photos have no strong pair (featureless ground?)", len(chance))
    return verified, inliers
