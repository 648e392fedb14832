"""The map stage: map, refine the lens, geo-register, judge, recover, report.

``map_and_register`` maps a database (``mapping``), refines the lens (``camera_model``),
geo-registers to EXIF GPS (``georef``) and judges the model (``verdict``). When the verdict is
not ``good`` it tries the recovery rungs (``RUNGS``, each a mapping of its own into
``OUT/recovery/RUNG``, under the stage's one time limit) and keeps the best attempt by the same
checks; every attempt is recorded in report.json (``recovery``). Then it writes the report and
the survey outputs.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path
from typing import Any, Mapping

import pycolmap

from .. import export
from . import camera_model as camera_models
from . import database, focal_trial, georef, mapping, report, verdict
from . import rolling_shutter as rolling
from .stages import Stages
from .time_limit import FIRST_ATTEMPT_SHARE

logger = logging.getLogger(__name__)

# RANSAC inlier threshold (m) for the Sim3 to GPS: ~3x the horizontal GPS error.
GEOREF_MAX_ERROR = 15.0
RECOVER = ("auto", "always", "never")
# What a mapping attempt leaves in its Stages' data, carried over from the attempt kept.
ATTEMPT_KEYS = ("rescue", "mapping_focal", "camera_model", "rolling_shutter", "focal_at_prior",
                "focal_vs_prior", "warnings", "dropped_far_from_gps", "map_time_limit", "gps_seeded")
REPORT_KEYS = (*ATTEMPT_KEYS, "steering", "recovery")
# The rungs, in order; each applies only where it changes something (``_rungs``).
RUNGS = ("focal-held", "focal-refined", "gps-seeded", "strong-priors", "without-contradicting")
# A first attempt that placed fewer than this share of the photos (the verdict's own line for
# photos placed consistently with their GPS) fragmented or stalled: the gps-seeded mapper,
# which places every photo with GPS and a verified pair, goes first.
FRAGMENTED_SHARE = 0.9
MAX_LEFT_OUT_SHARE = 0.3  # "without-contradicting" leaves out at most this share of the photos
# The first rung (the one whose cause is visible) gets half the time the first attempt left
# (time_limit.FIRST_ATTEMPT_SHARE keeps it), each later rung an equal share of what is left
# when it starts (the gps-seeded rung, which cannot be stopped midway, may use all of it); a
# rung whose share would be shorter than this does not start.
MIN_RUNG_S = 5.0


class _Attempt:
    """One way of mapping the database, into ``folder`` (its model in ``sparse/0``)."""

    def __init__(self, name: str, folder: Path, stages: Stages, options: Mapping[str, Any],
                 hold_focal: bool, deadline: mapping.Deadline | None = None,
                 mapper: str | None = None):
        self.name, self.folder, self.stages = name, folder, stages
        self.options, self.hold_focal, self.mapper = dict(options), hold_focal, mapper
        self.deadline = deadline or mapping.Deadline(None)
        self.rec: pycolmap.Reconstruction | None = None
        self.geo: georef.GeoResult | None = None
        self.report: dict[str, Any] = {}
        self.seconds = 0.0

    @property
    def model_dir(self) -> Path:
        return self.folder / "sparse" / "0"


class _Stage:
    """The settings every attempt shares."""

    def __init__(self, database_path, image_dir, gps, use_priors, verbose, max_error, vertical,
                 mapper, camera_model, gps_sigma_h, settings, deadline, readout_s=0.0, guide=None):
        self.database_path, self.image_dir, self.gps = Path(database_path), Path(image_dir), gps
        self.use_priors, self.verbose, self.max_error = use_priors, verbose, max_error
        self.vertical, self.mapper, self.camera_model = vertical, mapper, camera_model
        self.gps_sigma_h, self.settings, self.deadline = gps_sigma_h, settings, deadline
        self.readout_s, self.guide = readout_s, guide

    def map(self, a: _Attempt) -> None:
        """Map, refine the lens and compare the focal with its prior, into ``a``."""
        timer, auto = a.stages, self.camera_model == camera_models.AUTO
        for key in ATTEMPT_KEYS:
            timer.data.pop(key, None)
        t0 = time.perf_counter()

        def map_once(options: Mapping[str, Any] | None) -> pycolmap.Reconstruction | None:
            with timer.timed("map"):
                return mapping.run_mapping(self.database_path, self.image_dir, a.model_dir,
                                           use_priors=self.use_priors, verbose=self.verbose,
                                           options=options, mapper=a.mapper or self.mapper,
                                           notes=timer.data,
                                           hold_focal=auto and a.hold_focal, deadline=a.deadline,
                                           guide=self.guide)

        rec = camera_models.map_and_refine(map_once, a.options, timer, refine_lens=auto,
                                           out_of_time=a.deadline.passed)
        if rec is not None and self.readout_s > 0:
            t1 = time.perf_counter()
            timer.data["rolling_shutter"] = self.correct_readout(rec, a.deadline)
            timer.add("map", time.perf_counter() - t1)  # part of the map stage's time
        if rec is not None and auto and mapping.user_focal_choice(a.options) is None \
                and not a.deadline.passed():
            t1 = time.perf_counter()
            rec, decision = focal_trial.focal_at_prior(
                rec, focal_trial.prior_focals(self.database_path))
            if decision is not None:
                timer.data["focal_at_prior"] = decision
            timer.add("camera_model", time.perf_counter() - t1)
        if rec is not None and (auto or self.readout_s > 0):
            mapping.write_model(rec, a.model_dir)  # the refined lens, the corrected model
        if rec is not None:
            table, warnings = focal_trial.focal_against_prior(rec, self.database_path)
            if "warning" in timer.data.get("camera_model", {}):  # a held focal not re-mapped
                warnings.insert(0, timer.data["camera_model"]["warning"])
            timer.data["focal_vs_prior"] = table
            if warnings:
                timer.data["warnings"] = warnings
        timer.data["map_time_limit"] = a.deadline.note()
        a.rec, a.seconds = rec, time.perf_counter() - t0

    def correct_readout(self, rec: pycolmap.Reconstruction,
                        deadline: mapping.Deadline) -> dict[str, Any]:
        """The rolling-shutter correction of ``rec`` in place; what was done, for the report."""
        names = sorted(im.name for im in rec.images.values() if im.has_pose)
        if deadline.passed():
            msg = "rolling-shutter correction skipped: the map stage's time limit was reached"
            logger.warning("[map] %s", msg)
            return {"readout_s": self.readout_s, "photos_corrected": 0, "skipped": msg}
        times = rolling.capture_times(self.image_dir, names)
        if len(times) < 2:
            msg = (f"rolling-shutter correction skipped: {len(times)} of {len(names)} photos "
                   "have an EXIF capture time (DateTimeOriginal), at least 2 are needed")
            logger.warning("[map] %s", msg)
            return {"readout_s": self.readout_s, "photos_corrected": 0, "skipped": msg}
        return rolling.correct(rec, times, self.readout_s)

    def georegister(self, a: _Attempt) -> None:
        rec, timer = a.rec, a.stages
        if rec is None:
            return
        if not any(p is not None for p in self.gps.values()):
            a.geo = georef.GeoResult(None, False, "no image has GPS")
            return
        with timer.timed("georef"):
            a.geo = georef.georegister(rec, self.gps, max_error=self.max_error, vertical=self.vertical)
        if a.geo.registered:
            dropped = georef.drop_suspects(rec, a.geo)
            if dropped:
                timer.data["dropped_far_from_gps"] = dropped
                timer.save()  # the saved model no longer has them: a re-run must still know
            mapping.write_model(rec, a.model_dir)

    def judge(self, a: _Attempt) -> None:
        """``a.report``: report.json's content for the attempt, verdict first."""
        timer = a.stages
        rep = report.build_report(a.rec, len(self.gps), a.geo, timer.timings, self.settings,
                                  resumed=timer.resumed)
        for key in REPORT_KEYS:
            if key in timer.data:
                rep[key] = timer.data[key]
        shared = bool((rep.get("georegistration") or {}).get("cameras_share_view_direction"))
        a.report = {"verdict": verdict.decide(rep, self.gps_sigma_h, shared), **rep}

    def attempt(self, a: _Attempt) -> _Attempt:
        self.map(a)
        self.georegister(a)
        self.judge(a)
        return a


def _gps_median(a: _Attempt) -> float | None:
    return ((a.report.get("gps_residuals") or {}).get("horizontal_m") or {}).get("median")


def _rank(a: _Attempt) -> tuple:
    """Smaller is better: verdict, then photos placed consistently, then GPS residual."""
    v, median = a.report["verdict"], _gps_median(a)
    return (verdict.RANK[v["verdict"]], -v["registered_consistent"],
            float("inf") if median is None else median)


def _rungs(first: _Attempt, stage: _Stage, num_images: int
           ) -> list[tuple[str, dict, bool, str | None]]:
    """(name, mapper options, hold focal, mapper or None for the stage's) of each rung that
    changes something, in order."""
    out = []
    auto = stage.camera_model == camera_models.AUTO
    can_hold = auto and mapping.holds_focal(stage.database_path, stage.use_priors)
    # A focal mapped far from a trusted EXIF prior is a visible cause: every rung holds the
    # focal. A first attempt whose focal left its bound was mapped again held
    # (``mapping_focal``): holding it is done, and freeing it would only run away again
    bounded = "ran_to_x_exif" in (first.report.get("mapping_focal") or {})
    hold = first.hold_focal or bounded or (can_hold and focal_ran_away(first.report))
    if can_hold and not first.hold_focal and not bounded:
        out.append(("focal-held", first.options, True, None))
    elif auto and first.hold_focal:
        out.append(("focal-refined", first.options, False, None))
    if stage.use_priors and stage.mapper != "gps-seeded" and any(stage.gps.values()):
        seeded = ("gps-seeded", {}, hold, "gps-seeded")
        placed = first.report["verdict"]["registered_consistent"]
        out.insert(0 if placed < FRAGMENTED_SHARE * num_images else len(out), seeded)
    if stage.use_priors and stage.mapper not in ("global", "gps-seeded"):
        out.append(("strong-priors", {**first.options, "use_robust_loss_on_prior_position": False},
                    hold, None))
    off = first.report["verdict"]["inconsistent"]
    if off and len(off) <= MAX_LEFT_OUT_SHARE * num_images and stage.mapper == "incremental":
        with pycolmap.Database.open(str(stage.database_path)) as db:
            keep = sorted(im.name for im in db.read_all_images() if im.name not in off)
        out.append(("without-contradicting", {**first.options, "image_names": keep}, hold, None))
    return out


def focal_ran_away(rep: Mapping[str, Any]) -> bool:
    """Whether a camera's mapped focal is more than ``focal_trial.MAX_PRIOR_DEVIATION`` off its
    EXIF prior in report ``rep`` (its ``focal_vs_prior``)."""
    return any(abs(row["ratio"] - 1) > focal_trial.MAX_PRIOR_DEVIATION
               for row in (rep.get("focal_vs_prior") or {}).values())


def _record(a: _Attempt) -> dict[str, Any]:
    v = a.report["verdict"]
    return {"attempt": a.name, "verdict": v["verdict"], "placed": v["registered_consistent"],
            "registered": a.report.get("registered", 0),
            "gps_median_m": _gps_median(a),
            "first_reason": (v["reasons"] or [""])[0], "seconds": round(a.seconds, 1)}


def _recover(first: _Attempt, stage: _Stage, output_dir: Path, num_images: int,
             every: bool = False) -> _Attempt:
    """Try the rungs after a first attempt that is not good (``every``: all of them, not
    only until one is good); the best attempt by ``_rank``."""
    tried, best, stopped = [first], first, None
    rungs = _rungs(first, stage, num_images)
    for i, (name, options, hold, rung_mapper) in enumerate(rungs):
        # the gps-seeded mapper runs once, start to end, and cannot be stopped midway: a share
        # shorter than it needs would only mark a complete model as cut; what it leaves goes on
        if rung_mapper == "gps-seeded":
            fraction = 1.0
        else:
            fraction = 0.5 if i == 0 and len(rungs) > 1 else 1 / (len(rungs) - i)
        share = stage.deadline.share(fraction)
        if share.limit_s is not None and share.limit_s < MIN_RUNG_S:
            logger.warning("[recover] %.0f s left of the map stage's time limit for %d more "
                           "attempt(s): no further attempt", stage.deadline.left(), len(rungs) - i)
            stopped = "not enough time left for another attempt"
            break
        folder = output_dir / "recovery" / name
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        logger.info("[recover] verdict %s: trying %s%s", best.report["verdict"]["verdict"], name,
                    "" if share.limit_s is None else f" (up to {share.limit_s:.0f} s)")
        a = stage.attempt(_Attempt(name, folder, Stages(folder), options, hold, share, rung_mapper))
        tried.append(a)
        if a.rec is not None and _rank(a) < _rank(best):
            best = a
        if best.report["verdict"]["verdict"] == verdict.GOOD and not every:
            break
    first.stages.data["recovery"] = {"tried": [_record(a) for a in tried], "kept": best.name,
                                     **({"stopped": stopped} if stopped else {})}
    logger.info("[recover] kept %s (%s)", best.name, best.report["verdict"]["verdict"])
    return best


def map_and_register(database_path: str | Path, image_dir: str | Path, output_dir: str | Path,
                     gps: Mapping[str, georef.LLA | None], use_priors: bool = True,
                     verbose: bool = False, skip_mapping: bool = False,
                     max_error: float = GEOREF_MAX_ERROR, vertical: str = "auto",
                     stages: Stages | None = None,
                     settings: Mapping[str, Any] | None = None,
                     mapper_options: Mapping[str, Any] | None = None,
                     mapper: str = "incremental", camera_model: str | None = None,
                     hold_focal: bool = False,
                     gps_sigma_h: float = database.DEFAULT_GPS_STD[0],
                     time_limit_s: float | None = None,
                     recover: str = "auto", ortho: bool = True,
                     ortho_gsd: float | None = None,
                     rolling_shutter_readout: float = 0.0,
                     guide: mapping.Guide | None = None) -> pycolmap.Reconstruction | None:
    """Map (unless ``skip_mapping`` and a model exists), geo-register, judge, write the report.

    ``camera_model="auto"``: the database holds SIMPLE_RADIAL cameras; after mapping the model
    is refined under OPENCV where that is safe (``camera_model.refine``). ``time_limit_s``
    bounds every mapping pass and rung together (None: ``mapping.default_time_limit``; 0: no
    limit). ``recover``: ``auto`` tries the recovery rungs when the verdict is not good,
    ``always`` tries them all, ``never`` keeps the first model. ``ortho``, ``ortho_gsd``: the
    surface model and orthophoto of the exports (``export.write_all``).
    ``rolling_shutter_readout``: the sensor's readout time (s); after mapping, every attempt's
    model is corrected for it (``rolling_shutter.correct``). ``guide``: the run's descriptors,
    for the gps-seeded mapper's guided rematch (``rematch``)."""
    output_dir = Path(output_dir)
    timer = stages or Stages(output_dir)
    with pycolmap.Database.open(str(database_path)) as db:
        num_db_images = db.num_images()
        pixels = mapping.database_pixels(db) if time_limit_s is None else None
    deadline = mapping.Deadline(mapping.default_time_limit(num_db_images, pixels)
                                if time_limit_s is None else time_limit_s)
    stage = _Stage(database_path, image_dir, gps, use_priors, verbose, max_error, vertical,
                   mapper, camera_model, gps_sigma_h, settings, deadline,
                   readout_s=rolling_shutter_readout, guide=guide)
    # the first attempt leaves the rungs their share of the limit
    first_deadline = deadline if recover == "never" else deadline.share(FIRST_ATTEMPT_SHARE)
    first = _Attempt("first", output_dir, timer, mapper_options or {}, hold_focal, first_deadline)
    mapped = not (skip_mapping and mapping.is_complete(first.model_dir))
    if mapped:
        logger.info("[map] %s mapping%s", mapper, " with GPS priors" if use_priors else "")
        timer.data.pop("recovery", None)
        stage.map(first)
    else:
        timer.skip("map")
        first.rec = pycolmap.Reconstruction(str(first.model_dir))
    stage.georegister(first)
    stage.judge(first)
    kept = first
    wanted = recover == "always" or (recover == "auto" and
                                     first.report["verdict"]["verdict"] != verdict.GOOD)
    if mapped and wanted:  # a first attempt with no model at all is recovered too
        kept = _recover(first, stage, output_dir, num_db_images, every=recover == "always")
        timer.add("map", sum(a["seconds"] for a in timer.data["recovery"]["tried"][1:]))
        if kept is not first:
            shutil.rmtree(first.model_dir, ignore_errors=True)
            shutil.copytree(kept.model_dir, first.model_dir)
            for key in ATTEMPT_KEYS:
                timer.data.pop(key, None)
                if key in kept.stages.data:
                    timer.data[key] = kept.stages.data[key]
            timer.save()
        first.rec, first.geo = kept.rec, kept.geo
        stage.judge(first)  # the kept model, with the recovery record and the stage's times
    rec, rep = first.rec, first.report
    for line in rep.get("warnings") or []:
        logger.warning("warning: %s", line)
    if rep.get("dropped_far_from_gps"):
        dropped = rep["dropped_far_from_gps"]
        logger.warning("warning: %d photo(s) were placed far from their GPS (misregistered, or a "
                       "GPS glitch) and are left out: %s", len(dropped),
                       ", ".join(f"{n} ({d:.0f} m)" for n, d in list(dropped.items())[:5]))
    if first.geo is not None and first.geo.registered:
        s = first.geo.stats()
        logger.info("[georef] registered to GPS (%d/%d inliers): horizontal residual median "
                    "%.1f m, vertical median %.1f m", first.geo.num_inliers,
                    len(first.geo.residuals), s["horizontal_m"]["median"], s["vertical_m"]["median"])
    elif rec is not None and first.geo is not None and first.geo.reason == "no image has GPS":
        logger.warning("No image has GPS: the model is in an arbitrary frame and scale.")
    with timer.timed("report"):
        report.write_ply(rec, output_dir)
    rep["timings_s"] = dict(timer.timings)
    for line in rep["verdict"]["reasons"]:
        logger.warning("[verdict] %s: %s", rep["verdict"]["verdict"], line)
    report.write_json(output_dir / "report.json", rep)
    logger.info("[report] %s", output_dir / "report.json")
    # LAS, GeoJSON, KML, PNG, DSM, orthophoto, HTML; lists the files
    export.write_all(output_dir, image_dir=image_dir, ortho=ortho, ortho_gsd=ortho_gsd)
    return rec
