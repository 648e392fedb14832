"""Mapping with pycolmap: database -> the largest model in ``OUT/sparse/0``.

Three mappers, all pycolmap's own (``MAPPERS``): ``incremental`` (COLMAP's incremental SfM,
GPS position priors in bundle adjustment), ``global`` (GLOMAP: rotation averaging and global
positioning, one bundle adjustment; pycolmap 4.2 takes no position priors there) and
``hierarchical`` (the scene cut into overlapping clusters mapped incrementally, with the
priors, then merged). Every model is geo-registered afterwards (``reconstruct``), so all
three end in the same ENU frame.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
from pathlib import Path
from typing import Any, Mapping

import pycolmap
from tqdm.contrib.logging import logging_redirect_tqdm

from ..errors import UserError
from . import gps_seeded
from .map_progress import Progress, Stall, one_run
from .mapping_focal import (FIXED_FOCAL, FOCAL_OPTION, focal_bound, focal_note, holds_focal,  # noqa: F401
                            outside_bound, user_focal_choice)
from . import mapping_focal
from . import rescue as rescue_pass
from .rematch import Guide
from .database import set_colmap_verbosity
from .time_limit import Deadline, database_pixels, default_time_limit  # noqa: F401 (the stage's API)

logger = logging.getLogger(__name__)

MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin")
MAPPERS = ("incremental", "global", "hierarchical", "gps-seeded")
# Global bundle adjustment on a subset of the points that still covers every image (COLMAP's
# ba_global_ignore_redundant_points3D): about half the mapping time with priors, the same photos
# and, after --camera-model auto's final full adjustment, the same error (docs/results.md,
# "DRKF v2"). Each global adjustment stops once an iteration lowers the cost by less than 1e-6
# (COLMAP's default, 0, runs every one to its iteration cap): with GPS priors each costs 3.5x
# one without (docs/results.md, "Speed"). Mapper options given by the user override these.
DEFAULT_INCREMENTAL = {"mapper.ba_global_ignore_redundant_points3D": True,
                       "ba_global_function_tolerance": 1e-6}
def incremental_defaults(fixed_focal: bool, bound: Mapping[str, float] | None = None
                         ) -> dict[str, Any]:
    return {**DEFAULT_INCREMENTAL, **(FIXED_FOCAL if fixed_focal else dict(bound or {}))}


def is_complete(model_dir: str | Path) -> bool:
    """True if ``model_dir`` holds a binary model that pycolmap can read (with >= 1 image)."""
    model_dir = Path(model_dir)
    if not all((model_dir / f).is_file() for f in MODEL_FILES):
        return False
    try:
        return pycolmap.Reconstruction(str(model_dir)).num_reg_images() > 0
    except (ValueError, RuntimeError):
        return False


def set_options(target: Any, options: Mapping[str, Any],
                what: str = "pycolmap.IncrementalPipelineOptions") -> Any:
    """Set pycolmap option fields by name (``a.b`` for nested ones); an unknown name is a
    ``UserError`` naming it, not a silent no-op."""
    for key, value in options.items():
        obj, *path = [target, *key.split(".")]
        for part in path[:-1]:
            obj = getattr(obj, part, None)
        if obj is None or not hasattr(obj, path[-1]):
            raise UserError(f"unknown mapper option {key!r} (see {what})")
        try:
            setattr(obj, path[-1], value)
        except (TypeError, ValueError):
            current = getattr(obj, path[-1])  # pybind11's message lists the whole options object
            raise UserError(f"mapper option {key}={value!r}: expects a "
                            f"{type(current).__name__} (currently {current!r})") from None
    return target


def database_has_priors(database_path: str | Path) -> bool:
    with pycolmap.Database.open(str(database_path)) as db:
        return db.num_pose_priors() > 0


def _models_on_disk(work: Path) -> dict[int, pycolmap.Reconstruction]:
    """The models a cancelled incremental pass left in ``work`` (``work/<idx>``)."""
    out = {}
    for d in sorted(work.iterdir()):
        if d.name.isdigit() and is_complete(d):
            out[int(d.name)] = pycolmap.Reconstruction(str(d))
    return out


def check_mapper(mapper: str) -> str:
    if mapper not in MAPPERS:
        raise UserError(f"mapper must be one of {', '.join(MAPPERS)}, not {mapper!r}")
    return mapper


def _incremental(database_path: Path, image_dir: Path, work: Path, use_priors: bool,
                 random_seed: int, num_threads: int, options: Mapping[str, Any],
                 num_images: int, input_path: Path | None = None,
                 fixed_focal: bool = False, deadline: Deadline | None = None) -> dict:
    pipeline = pycolmap.IncrementalPipelineOptions(
        num_threads=num_threads, random_seed=random_seed,
        use_prior_position=use_priors,
        use_robust_loss_on_prior_position=use_priors)
    left = deadline.left() if deadline is not None else None
    limit = {"max_runtime_seconds": left} if left is not None else {}
    bound = focal_bound(database_path, use_priors)
    set_options(pipeline, {**incremental_defaults(fixed_focal, bound), **limit, **options})
    start = pycolmap.Reconstruction(str(input_path)).num_reg_images() if input_path else 0
    stall_s = deadline.stall_s() if deadline is not None else None
    stall = Stall(stall_s, num_images, start) if stall_s else None
    with Progress(num_images, start, stall) as progress, logging_redirect_tqdm(), \
            (stall or contextlib.nullcontext()):
        try:
            return pycolmap.incremental_mapping(
                str(database_path), str(image_dir), str(work), options=pipeline,
                input_path=str(input_path or ""),
                initial_image_pair_callback=progress.initial_pair,
                next_image_callback=progress.next_image,
                cancellation_token=stall.token if stall else None)
        except InterruptedError:  # the stall watch cancelled the pass: its models are on disk
            if stall is None or not stall.stalled:
                raise
            logger.warning("[map] the largest model (%d photos) has not grown for %.0f s: this "
                           "pass is stopped and its models kept", stall.best, stall.seconds)
            if deadline is not None:
                deadline.stalled = stall.seconds
            return _models_on_disk(work)


def _global(database_path: Path, image_dir: Path, work: Path, use_priors: bool,
            random_seed: int, num_threads: int, options: Mapping[str, Any],
            num_images: int, fixed_focal: bool = False, deadline: Deadline | None = None) -> dict:
    # pycolmap's global pipeline has no runtime limit: the deadline cannot stop it
    if use_priors:
        logger.info("[map] the global mapper takes no GPS priors (pycolmap %s); the model is "
                    "geo-registered to GPS afterwards", pycolmap.__version__)
    pipeline = pycolmap.GlobalPipelineOptions(num_threads=num_threads, random_seed=random_seed)
    pipeline.mapper.random_seed = random_seed
    pipeline.mapper.num_threads = num_threads
    set_options(pipeline, options, "pycolmap.GlobalPipelineOptions")
    return one_run("global", pycolmap.global_mapping, database_path, image_dir, work, pipeline)


def _hierarchical(database_path: Path, image_dir: Path, work: Path, use_priors: bool,
                  random_seed: int, num_threads: int, options: Mapping[str, Any],
                  num_images: int, fixed_focal: bool = False, deadline: Deadline | None = None) -> dict:
    pipeline = pycolmap.HierarchicalPipelineOptions(num_threads=num_threads)
    inc = pipeline.incremental_options
    inc.random_seed, inc.num_threads = random_seed, num_threads
    if deadline is not None and deadline.left() is not None:
        inc.max_runtime_seconds = deadline.left()  # per cluster: an upper bound, not the total
    inc.use_prior_position = inc.use_robust_loss_on_prior_position = use_priors
    set_options(inc, incremental_defaults(fixed_focal, focal_bound(database_path, use_priors)))
    set_options(pipeline, hierarchical_options(pipeline, options),
                "pycolmap.HierarchicalPipelineOptions")
    return one_run("hierarchical", pycolmap.hierarchical_mapping, database_path, image_dir, work,
                    pipeline)


def hierarchical_options(pipeline: Any, options: Mapping[str, Any]) -> dict[str, Any]:
    """``options`` with the names of its clusters' incremental settings (e.g.
    ``ba_refine_focal_length``) under ``incremental_options.``, where pycolmap keeps them."""
    def route(key: str) -> str:
        head = key.split(".")[0]
        if not hasattr(pipeline, head) and hasattr(pipeline.incremental_options, head):
            return f"incremental_options.{key}"
        return key
    return {route(k): v for k, v in options.items()}


def incremental_part(options: Mapping[str, Any]) -> dict[str, Any]:
    """The clusters' incremental settings among hierarchical mapper ``options`` (named as
    ``hierarchical_options`` routes them), for an incremental pass over the merged model."""
    prefix = "incremental_options."
    routed = hierarchical_options(pycolmap.HierarchicalPipelineOptions(), options)
    return {k[len(prefix):]: v for k, v in routed.items() if k.startswith(prefix)}


def _largest(models: Mapping[int, pycolmap.Reconstruction]) -> pycolmap.Reconstruction:
    return models[max(models, key=lambda k: (models[k].num_reg_images(),
                                             models[k].num_points3D()))]


def _non_empty(models: Mapping[int, pycolmap.Reconstruction] | None
               ) -> dict[int, pycolmap.Reconstruction]:
    return {k: m for k, m in (models or {}).items() if m.num_reg_images() > 0}


def _gps_seeded(database_path: Path, image_dir: Path, work: Path, use_priors: bool,
                random_seed: int, num_threads: int, options: Mapping[str, Any],
                num_images: int, fixed_focal: bool = False, deadline: Deadline | None = None,
                guide: "Guide | None" = None, notes: dict[str, Any] | None = None) -> dict:
    if any(k != FOCAL_OPTION for k in options):  # the focal choice is read by run_mapping
        raise UserError(f"the gps-seeded mapper takes no --mapper-option but {FOCAL_OPTION}")
    if not use_priors:
        raise UserError("the gps-seeded mapper needs GPS priors: photos with EXIF GPS, and "
                        "priors not turned off")
    def seeded(db: str, images: str, out: str, options: dict[str, Any]) -> dict:
        return gps_seeded.run(db, images, out, **options)

    return one_run("gps-seeded", seeded, database_path, image_dir, work,
                   {"refine_focal": not fixed_focal, "guide": guide, "notes": notes})


_RUNNERS = {"incremental": _incremental, "global": _global, "hierarchical": _hierarchical,
            "gps-seeded": _gps_seeded}
# The mappers whose left-out photos get the incremental second pass, which adds the GPS priors:
# their models are in the priors' frame already; global's is in a frame of its own.
RESCUED = ("incremental", "hierarchical", "gps-seeded")


def run_mapping(database_path: str | Path, image_dir: str | Path, model_dir: str | Path,
                use_priors: bool = True, random_seed: int = 0, num_threads: int = 2,
                verbose: bool = False, options: Mapping[str, Any] | None = None,
                mapper: str = "incremental", rescue: bool = True,
                notes: dict[str, Any] | None = None, hold_focal: bool = False,
                deadline: Deadline | None = None, guide: Guide | None = None
                ) -> pycolmap.Reconstruction | None:
    """Map with ``mapper`` (``MAPPERS``); writes the largest model to ``model_dir`` and
    returns it.

    ``options`` are set on the mapper's pycolmap options (Incremental-, Global- or
    HierarchicalPipelineOptions) by name
    (nested ones with a dot: ``{"mapper.init_min_num_inliers": 50}``). With ``use_priors``
    (and priors in the database) the incremental and hierarchical mappers add the GPS position
    priors to bundle adjustment with a robust loss, and the model comes out in their (ENU)
    frame. Returns None when nothing could be reconstructed. Other models are left in
    ``model_dir/../models``. With ``rescue`` (incremental and hierarchical mappers), photos
    left out get a second, incremental pass from the model with relaxed thresholds
    (``sfm.rescue``); its decision goes to ``notes["rescue"]``. ``hold_focal``: the caller
    refines the lens afterwards, so the focal may stay at its EXIF prior while mapping
    (``FIXED_FOCAL``, ``holds_focal``); what was done goes to ``notes["mapping_focal"]``.
    ``deadline``: the stage's time limit (``Deadline``); past it no further pass starts.
    ``guide``: the run's descriptors, for the gps-seeded mapper to match weak overlapping pairs
    again inside the windows its model predicts (``rematch``).
    """
    check_mapper(mapper)
    set_colmap_verbosity(verbose)
    model_dir = Path(model_dir)
    work = model_dir.parent / "models"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    use_priors = use_priors and database_has_priors(database_path)
    with pycolmap.Database.open(str(database_path)) as db:
        num_images = db.num_images()
    choice = user_focal_choice(options)
    freed = choice is not None and bool(choice[1])  # the user's choice: COLMAP's defaults
    # the global mapper takes no priors, so nothing holds its scale against a held focal
    # the gps-seeded mapper's poses come from GPS at the EXIF focal: it holds that focal
    # wherever there is one (the lens refinement of --camera-model auto frees it afterwards)
    fixed_focal = ((hold_focal or mapper == "gps-seeded") and not freed and mapper != "global"
                   and holds_focal(database_path, use_priors))
    if notes is not None:
        notes["mapping_focal"] = focal_note(fixed_focal, use_priors, mapper, options or {},
                                              hold_focal)
    extra = {"guide": guide, "notes": notes} if mapper == "gps-seeded" else {}

    def run(fixed: bool) -> dict[int, pycolmap.Reconstruction]:
        return _non_empty(_RUNNERS[mapper](Path(database_path), Path(image_dir), work, use_priors,
                                           random_seed, num_threads, options or {}, num_images,
                                           fixed_focal=fixed, deadline=deadline, **extra))

    bounded = (not fixed_focal and not freed and mapper in ("incremental", "hierarchical")
               and bool(focal_bound(database_path, use_priors)))
    if bounded and notes is not None:
        notes["mapping_focal"]["bound_x_exif"] = list(mapping_focal.FOCAL_BOUND)
    models = run(fixed_focal)
    ran = outside_bound(_largest(models), database_path) if bounded and models else None
    if ran is not None and not (deadline is not None and deadline.passed()):
        logger.warning("[map] the focal ran to %.2fx its EXIF value, outside %.2g-%.2gx: not a "
                       "lens but a wrong model; mapping again with the EXIF focal held", ran,
                       *mapping_focal.FOCAL_BOUND)
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir(parents=True)
        fixed_focal = True
        models = run(True)
        if notes is not None:
            notes["mapping_focal"].update(
                held=True, ran_to_x_exif=round(ran, 3),
                reason="the focal ran outside the bound around its EXIF value while mapping: "
                       "mapped again with it held; the lens refinement frees it")
    out_of_time = deadline is not None and deadline.passed()
    if not models and rescue and mapper == "incremental" and not out_of_time:
        logger.info("[map] no initial pair found; trying once more with a relaxed initial pair "
                    "(%s)", ", ".join(f"{k}={v}" for k, v in rescue_pass.RELAXED_INIT.items()))
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir(parents=True)
        models = _non_empty(_incremental(Path(database_path), Path(image_dir), work, use_priors,
                                         random_seed, num_threads,
                                         {**rescue_pass.RELAXED_INIT, **(options or {})},
                                         num_images, fixed_focal=fixed_focal, deadline=deadline))
        if notes is not None:
            notes["rescue"] = {"tried": True, "relaxed": rescue_pass.RELAXED_INIT,
                               "kept": "relaxed initial pair" if models else "none",
                               "reason": "the first pass built no model"}
    if not models:
        logger.warning("Mapping: no model could be built (too few verified matches?).")
        return None
    rec = _largest(models)
    if len(models) > 1:
        logger.warning("Mapping: the images split into %d models; keeping the largest "
                       "(%d images); the others are in %s.", len(models),
                       rec.num_reg_images(), work)
        for k, m in models.items():  # global/hierarchical return models without writing them
            if not (work / str(k)).is_dir():
                write_model(m, work / str(k))
    if deadline is not None and deadline.passed():
        logger.warning("[map] the map stage's time limit (%.0f s) was reached: the model built "
                       "so far is kept and no further pass starts (--map-time-limit)", deadline.limit_s)
    elif rescue and mapper in RESCUED and rec.num_reg_images() < num_images:
        inc_options = (dict(options or {}) if mapper == "incremental" else {}
                       if mapper == "gps-seeded" else incremental_part(options or {}))
        first_dir, second = work / "first", work / "second"
        write_model(rec, first_dir)
        second.mkdir()
        # a gps-seeded model continues over the pairs it was built from: the pairs it left
        # out (only a fundamental matrix explains them) would bend it
        seeded_db = work / gps_seeded.CALIBRATED_DB
        pass_db = seeded_db if mapper == "gps-seeded" and seeded_db.is_file() else Path(database_path)
        rec, decision = rescue_pass.second_pass(
            rec, first_dir, second,
            lambda out, opts, start: _incremental(pass_db, Path(image_dir), out,
                                                  use_priors, random_seed, num_threads, opts,
                                                  num_images, input_path=start,
                                                  fixed_focal=fixed_focal, deadline=deadline),
            inc_options)
        shutil.rmtree(first_dir)  # the kept model is written to model_dir below
        shutil.rmtree(second)
        if notes is not None:
            notes["rescue"] = decision
    write_model(rec, model_dir)
    if len(models) == 1:
        shutil.rmtree(work, ignore_errors=True)
    logger.info("Mapping (%s): %d images registered, %d points, %.2f px mean reprojection "
                "error%s", mapper, rec.num_reg_images(), rec.num_points3D(),
                rec.compute_mean_reprojection_error(),
                " (GPS priors)" if use_priors and mapper != "global" else "")
    return rec


def write_model(rec: pycolmap.Reconstruction, model_dir: str | Path) -> None:
    """Write a binary model so that a crash midway cannot leave a 'complete' looking folder."""
    model_dir = Path(model_dir)
    tmp = model_dir.with_name(model_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rec.write(str(tmp))
    shutil.rmtree(model_dir, ignore_errors=True)
    tmp.rename(model_dir)
