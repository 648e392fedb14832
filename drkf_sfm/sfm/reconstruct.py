"""``drkf-sfm reconstruct``: a folder of drone photos -> a geo-registered COLMAP model.

Stages (each a call into its own module): extract -> pairs -> match -> import -> map ->
georef -> report, all into one output folder::

    OUT/features.h5 pairs.txt matches.h5 database.db sparse/0/ points.ply report.json
        overview.png state.json .lock

A re-run of the same command continues where the last one stopped: extraction and matching
resume inside their HDF5 files, and ``state.json`` records what each finished stage was made
from, so a stage whose inputs did not change is skipped.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
import pycolmap

from .. import export
from ..errors import UserError
from ..features import h5io
from . import database, exif, georef, mapping, report

logger = logging.getLogger(__name__)

PAIR_STRATEGIES = ("gps", "exhaustive", "sequential")
# Without GPS, exhaustive pairs up to this many images, sequential pairs beyond.
MAX_EXHAUSTIVE = 60
# RANSAC inlier threshold (m) for the Sim3 to GPS: ~3x the horizontal GPS error.
GEOREF_MAX_ERROR = 15.0

# Settings that change what is in features.h5: a different value cannot resume that file. The
# fingerprint covers new weights (an upgraded package) and library versions, which the conf
# name alone does not.
_FEATURE_SETTINGS = ("features", "feature_fingerprint", "max_keypoints", "resize_max")


@contextlib.contextmanager
def output_lock(output_dir: Path) -> Iterator[None]:
    """Hold ``OUT/.lock`` for the run; a second concurrent run stops with a clear message.

    An OS-level lock (flock) is released by the kernel when the process dies, so a crashed
    run never leaves a stale lock behind.
    """
    path = output_dir / ".lock"
    try:
        f = open(path, "a+")
    except OSError as e:
        raise UserError(f"cannot write to the output folder {output_dir}: {e.strerror}") from e
    try:
        try:
            import fcntl
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # no flock (Windows): best effort, no lock
            pass
        except OSError:
            f.seek(0)
            pid = f.read().strip() or "?"
            raise UserError(f"another drkf-sfm run (pid {pid}) is using {output_dir}; wait for "
                            "it to finish or choose another --output") from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        yield
    finally:
        f.close()


def prepare_output(output_dir: str | Path) -> Path:
    output_dir = Path(output_dir)
    if output_dir.exists() and not output_dir.is_dir():
        raise UserError(f"the output {output_dir} exists and is not a folder")
    try:
        output_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create the output folder {output_dir}: {e.strerror}") from e
    if not os.access(output_dir, os.W_OK | os.X_OK):
        raise UserError(f"cannot write to the output folder {output_dir}")
    return output_dir


def image_names(image_dir: str | Path) -> list[str]:
    from ..features.images import list_images

    image_dir = Path(image_dir)
    if not image_dir.exists():
        raise UserError(f"the image folder {image_dir} does not exist")
    if not image_dir.is_dir():
        raise UserError(f"{image_dir} is not a folder")
    names = []
    for n in list_images(image_dir):
        p = Path(n)
        names.append(p.relative_to(image_dir).as_posix() if p.is_absolute() else p.as_posix())
    if not names:
        raise UserError(f"no images (jpg, png, tif) in {image_dir}")
    return sorted(names)


def _digest(*parts: Any) -> str:
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def _file_digest(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest() if path.is_file() else ""


class _State:
    """``state.json``: for each finished stage, a digest of what it was made from."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.data: dict[str, Any] = json.loads(path.read_text())
        except (OSError, ValueError):
            self.data = {}

    def done(self, stage: str, digest: str) -> bool:
        return self.data.get(stage) == digest

    def mark(self, stage: str, digest: str) -> None:
        self.data[stage] = digest
        report.write_json(self.path, self.data)

    def forget(self, *stages: str) -> None:
        for s in stages:
            self.data.pop(s, None)
        report.write_json(self.path, self.data)


class _Timer:
    """Seconds per stage. With a ``_State``, times are kept in state.json, so a resumed run
    still reports what each stage it skipped took when it ran."""

    def __init__(self, state: _State | None = None) -> None:
        self.timings: dict[str, Any] = {}
        self.resumed: list[str] = []
        self.state = state

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        self.timings[name] = round(time.perf_counter() - t0, 2)
        if self.state is not None:  # written to disk with the stage's mark()
            self.state.data.setdefault("timings_s", {})[name] = self.timings[name]

    def skip(self, name: str) -> None:
        recorded = self.state.data.get("timings_s", {}) if self.state is not None else {}
        self.timings[name] = recorded.get(name)
        self.resumed.append(name)
        logger.info("[%s] already done, skipped", name)


def map_and_register(database_path: str | Path, image_dir: str | Path, output_dir: str | Path,
                     gps: Mapping[str, georef.LLA | None], use_priors: bool = True,
                     verbose: bool = False, skip_mapping: bool = False,
                     max_error: float = GEOREF_MAX_ERROR, vertical: str = "auto",
                     timer: _Timer | None = None,
                     settings: Mapping[str, Any] | None = None
                     ) -> pycolmap.Reconstruction | None:
    """Map (unless ``skip_mapping`` and a model exists), geo-register, write the report."""
    output_dir = Path(output_dir)
    model_dir = output_dir / "sparse" / "0"
    timer = timer or _Timer()
    if skip_mapping and mapping.is_complete(model_dir):
        timer.skip("map")
        rec: pycolmap.Reconstruction | None = pycolmap.Reconstruction(str(model_dir))
    else:
        logger.info("[map] incremental mapping%s", " with GPS priors" if use_priors else "")
        with timer.stage("map"):
            rec = mapping.run_mapping(database_path, image_dir, model_dir,
                                      use_priors=use_priors, verbose=verbose)

    geo = None
    if rec is not None and any(p is not None for p in gps.values()):
        with timer.stage("georef"):
            geo = georef.georegister(rec, gps, max_error=max_error, vertical=vertical)
        if geo.registered:
            mapping.write_model(rec, model_dir)
            s = geo.stats()
            logger.info("[georef] registered to GPS (%d/%d inliers): horizontal residual "
                        "median %.1f m, vertical median %.1f m", geo.num_inliers,
                        len(geo.residuals), s["horizontal_m"]["median"],
                        s["vertical_m"]["median"])
            bad = geo.suspects()
            if bad:
                logger.warning("warning: %d image(s) sit far from their GPS after registration "
                               "(likely misregistered, or a GPS glitch): %s", len(bad),
                               ", ".join(f"{n} ({geo.residuals[n][0]:.0f} m)" for n in bad[:5]))
    elif rec is not None:
        geo = georef.GeoResult(None, False, "no image has GPS")
        logger.warning("No image has GPS: the model is in an arbitrary frame and scale.")

    with timer.stage("report"):
        report.write_figures(rec, geo, output_dir)
    rep = report.build_report(rec, len(gps), geo, timer.timings, settings, resumed=timer.resumed)
    report.write_json(output_dir / "report.json", rep)
    logger.info("[report] %s", output_dir / "report.json")
    export.write_all(output_dir, image_dir=image_dir)  # LAS, GeoJSON, KML, HTML; lists outputs
    return rec


def main(image_dir: str | Path, output_dir: str | Path, features: str = "drkf",
         pairs: str = "gps", num_neighbors: int = 20, max_keypoints: int = 4096,
         resize_max: int = 1600, device: str = "auto", use_priors: bool = True,
         verbose: bool = False, overwrite: bool = False, camera_mode: str = "per-camera",
         camera_model: str = database.DEFAULT_CAMERA_MODEL,
         gps_std: tuple[float, float] = database.DEFAULT_GPS_STD,
         georef_vertical: str = "auto") -> pycolmap.Reconstruction | None:
    """Run the whole pipeline; returns the (geo-registered) model, or None if mapping failed.

    Images without GPS make the run fall back to exhaustive (or, for many images, sequential)
    pairs and an unregistered model without priors. ``georef_vertical`` is passed to
    ``georef.georegister`` (``auto`` levels nadir surveys instead of trusting GPS altitude).
    """
    if georef_vertical not in georef.VERTICAL_MODES:
        raise UserError(f"vertical mode must be one of {', '.join(georef.VERTICAL_MODES)}")
    if pairs not in PAIR_STRATEGIES:
        raise UserError(f"--pairs must be one of {', '.join(PAIR_STRATEGIES)}, not {pairs!r}")
    image_dir = Path(image_dir)
    names = image_names(image_dir)
    output_dir = prepare_output(output_dir)
    with output_lock(output_dir):
        return _run(image_dir, output_dir, names, features, pairs, num_neighbors,
                    max_keypoints, resize_max, device, use_priors, verbose, overwrite,
                    camera_mode, camera_model, gps_std, georef_vertical)


def _run(image_dir: Path, out: Path, names: list[str], features: str, pairs: str,
         num_neighbors: int, max_keypoints: int, resize_max: int, device: str,
         use_priors: bool, verbose: bool, overwrite: bool, camera_mode: str,
         camera_model: str, gps_std: tuple[float, float], georef_vertical: str
         ) -> pycolmap.Reconstruction | None:
    from ..features import extract
    from ..features.extractors import fingerprint_of
    from ..matching import match as matcher
    from ..matching import pairs as pairs_mod

    feature_path, pairs_path = out / "features.h5", out / "pairs.txt"
    match_path, db_path = out / "matches.h5", out / "database.db"
    state = _State(out / "state.json")
    settings = {"features": features, "feature_fingerprint": fingerprint_of(features, max_keypoints),
                "max_keypoints": max_keypoints, "resize_max": resize_max, "pairs": pairs,
                "num_neighbors": num_neighbors, "use_priors": use_priors, "camera_mode": camera_mode,
                "camera_model": camera_model,
                "gps_std_m": list(gps_std), "georef_vertical": georef_vertical}
    if overwrite:
        for p in (pairs_path, db_path, out / "state.json"):
            p.unlink(missing_ok=True)
        shutil.rmtree(out / "sparse", ignore_errors=True)
        state = _State(out / "state.json")
    old = state.data.get("settings", {})
    changed = [k for k in _FEATURE_SETTINGS if k in old and old[k] != settings[k]]
    if changed and feature_path.exists():
        raise UserError(f"{out} holds features made with other settings ("
                        + ", ".join(f"{k}={old[k]}" for k in changed)
                        + "); pass --overwrite or choose another --output")
    state.data["settings"] = settings
    timer = _Timer(state)

    # 1. features. Unreadable or too small photos are skipped there with a warning each.
    key = _digest(names, settings["features"], settings["feature_fingerprint"], max_keypoints,
                  resize_max)
    if state.done("extract", key) and feature_path.is_file():
        timer.skip("extract")
    else:
        logger.info("[extract] %s features of %d images", features, len(names))
        with timer.stage("extract"):
            extract.main(features, image_dir, feature_path, image_list=names,
                         resize_max=resize_max, max_keypoints=max_keypoints, device=device,
                         overwrite=overwrite)
        state.mark("extract", key)
    # Later stages only see photos with features: one broken file must neither stop the run
    # nor (having no GPS) switch hundreds of photos to exhaustive pairs.
    have = set(h5io.list_names(feature_path))
    usable = [n for n in names if n in have]
    if len(usable) < len(names):
        logger.warning("%d of %d images have no features and are left out (e.g. %s)",
                       len(names) - len(usable), len(names),
                       next(n for n in names if n not in have))
    if len(usable) < 2:
        raise UserError(f"only {len(usable)} of {len(names)} images in {image_dir} could be "
                        "read; a reconstruction needs at least 2")

    # GPS decides the pairing and whether priors and geo-registration are possible.
    gps = {n: exif.read_gps(image_dir / n) if n in have else None for n in names}
    with_gps = [n for n in usable if gps[n] is not None]
    if len(with_gps) < len(usable):
        logger.warning("%d of %d images have no GPS in EXIF%s", len(usable) - len(with_gps),
                       len(usable), " (e.g. %s)" % next(n for n in usable if gps[n] is None))
    # With GPS on at least two photos the GPS strategy pairs the others itself
    # (pairs.from_gps: exhaustively or sequentially), so one photo without a fix costs little.
    if pairs == "gps" and len(with_gps) < 2:
        pairs = "exhaustive" if len(usable) <= MAX_EXHAUSTIVE else "sequential"
        logger.warning("Falling back to %s pairs.", pairs)
    priors = use_priors and len(with_gps) >= 3
    if priors:
        origin = georef.enu_origin(gps)
        assert origin is not None
        enu = georef.to_enu(gps, origin)
        reason = georef.degenerate_reason(np.array(list(enu.values())))
        if reason:
            logger.warning("Mapping without GPS priors: %s.", reason)
            priors = False
    elif use_priors and with_gps:
        logger.warning("Fewer than 3 images with GPS: no priors, no geo-registration.")

    # 2. pairs
    key = _digest(usable, pairs, num_neighbors)
    if state.done("pairs", key) and pairs_path.is_file():
        timer.skip("pairs")
    else:
        logger.info("[pairs] %s pairs", pairs)
        with timer.stage("pairs"):
            pairs_mod.main(image_dir, pairs_path, strategy=pairs, num_neighbors=num_neighbors,
                           image_list=usable, gps=gps)
        state.mark("pairs", key)

    # 3. matches
    key = _digest(state.data["extract"], _file_digest(pairs_path))
    if state.done("match", key) and match_path.is_file():
        timer.skip("match")
    else:
        logger.info("[match] %d pairs", len(pairs_mod.read_pairs(pairs_path)))
        with timer.stage("match"):
            matcher.main("mutual-nn", pairs_path, feature_path, match_path, device=device,
                         overwrite=overwrite)
        state.mark("match", key)

    # 4. COLMAP database
    # SIMPLE_RADIAL (the default before OPENCV) keeps its old key, so databases made then resume
    key = _digest(state.data["match"], camera_mode, list(gps_std) if priors else None,
                  *([camera_model] if camera_model != "SIMPLE_RADIAL" else []))
    if state.done("import", key) and db_path.is_file():
        timer.skip("import")
    else:
        state.forget("import", "map")
        logger.info("[import] COLMAP database%s", " with GPS priors" if priors else "")
        with timer.stage("import"):
            database.import_features(image_dir, db_path, feature_path, match_path, pairs_path,
                                     camera_mode=camera_mode, camera_model=camera_model,
                                     gps_std=gps_std if priors else None, gps=gps,
                                     verbose=verbose)
        state.mark("import", key)

    # 5-7. map, geo-register, report
    key = _digest(state.data["import"], priors)
    skip = state.done("map", key)
    if not skip:
        state.forget("map")
    rec = map_and_register(db_path, image_dir, out, gps, use_priors=priors, verbose=verbose,
                           skip_mapping=skip, vertical=georef_vertical, timer=timer,
                           settings=settings)
    if rec is not None:
        state.mark("map", key)
    return rec
