"""``drkf-sfm reconstruct``: a folder of drone photos -> a geo-registered COLMAP model.

Stages (each a call into its own module): extract -> pairs -> match -> import -> map ->
georef -> report -> exports, all into one output folder (docs/outputs.md)::

    OUT/features.h5 pairs.txt matches.h5 database.db sparse/0/ points.ply report.json
        overview.png state.json .lock ...

Python: ``main(ReconstructConf(features="sift"), image_dir, output_dir)`` (every setting of the
command line is a field), or ``run(image_dir, output_dir, features="sift")``. A re-run continues
where the last one stopped: extraction and matching resume inside their HDF5 files, and
``state.json`` (``sfm.stages``) records what each finished stage was made from, so a stage
whose inputs did not change is skipped. EXIF is read once, into a ``Survey``.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import UserError
from ..features import confs as feature_confs
from ..features import h5io
from ..features.images import image_names
from . import camera_model as camera_models
from . import database, georef, mapping, rematch
from .map_stage import GEOREF_MAX_ERROR, RECOVER, map_and_register  # noqa: F401 (the stage's API)
from .output_folder import output_lock, prepare_output
from .stages import Stages, digest, file_digest
from .survey import Survey

logger = logging.getLogger(__name__)


# Settings that change what is in features.h5: a different value cannot resume that file. The
# fingerprint covers new weights (an upgraded package) and library versions, which the conf
# name alone does not.
_FEATURE_SETTINGS = ("features", "feature_fingerprint", "max_keypoints", "resize_max")


@dataclass
class ReconstructConf:
    """Every setting of ``drkf-sfm reconstruct`` (the command-line defaults)."""

    features: str | dict = feature_confs.DEFAULT  # a features.confs name, a .pt path or a conf dict
    max_keypoints: int = 4096
    resize_max: int | None = 1600
    # a name from matching.confs or a conf dict; "auto": the one measured best with the
    # features (matching.confs.for_features)
    matcher: str | dict = "auto"
    pairs: str = "gps"  # gps | exhaustive | sequential
    num_neighbors: int = 20
    use_priors: bool = True
    gps_std: tuple[float, float] = database.DEFAULT_GPS_STD
    camera_mode: str = "per-camera"
    camera_model: str = "auto"  # or a COLMAP model of database.CAMERA_MODELS
    georef_vertical: str = "auto"
    mapper: str = "incremental"  # incremental | global | hierarchical (mapping.MAPPERS)
    # passed on to the mapper's pycolmap options (e.g. {"min_num_matches": 10})
    mapper_options: dict = field(default_factory=dict)
    # with camera_model "auto": the focal stays at its EXIF prior while mapping and the lens
    # refinement frees it (mapping.FIXED_FOCAL). Off by default: faster on small surveys, but a
    # 2,000-photo flat block came out domed (docs/results.md, "The focal and the dome").
    hold_focal: bool = False
    # seconds for the map stage, every pass included; None: mapping.default_time_limit, 0: none
    map_time_limit: float | None = None
    recover: str = "auto"  # auto | always | never: the recovery rungs (map_stage.RUNGS)
    # the sensor's readout time (s): the model is corrected for it after mapping
    # (sfm.rolling_shutter); 0: a global shutter
    rolling_shutter_readout: float = 0.0
    ortho: bool = True  # dsm.tif and orthophoto.tif (export.dsm, export.orthophoto)
    ortho_gsd: float | None = None  # the orthophoto's pixel (m); None: the photos' own
    executor: str = "local"  # local | dask | ray: where extraction and matching compute
    cluster: str | None = None  # the Dask scheduler / Ray head; None: a local cluster
    device: str = "auto"
    verbose: bool = False
    overwrite: bool = False

    def check(self) -> None:
        from ..matching.pairs import STRATEGIES

        if self.georef_vertical not in georef.VERTICAL_MODES:
            raise UserError(f"vertical mode must be one of {', '.join(georef.VERTICAL_MODES)}")
        if self.pairs not in STRATEGIES:
            raise UserError(f"--pairs must be one of {', '.join(STRATEGIES)}, not {self.pairs!r}")
        if self.camera_mode not in database.CAMERA_MODES:
            raise UserError(f"camera mode must be one of {', '.join(database.CAMERA_MODES)}")
        if self.camera_model not in (camera_models.AUTO, *database.CAMERA_MODELS):
            raise UserError(f"camera model must be auto or one of {', '.join(database.CAMERA_MODELS)}")
        camera_models.check_hold_focal(self.hold_focal, self.camera_model)
        if self.recover not in RECOVER:
            raise UserError(f"--recover must be one of {', '.join(RECOVER)}, not {self.recover!r}")
        mapping.check_mapper(self.mapper)
        from ..executor import ENGINES

        if self.executor not in ENGINES:
            raise UserError(f"--executor must be one of {', '.join(ENGINES)}, not {self.executor!r}")
        from ..matching import confs as match_confs

        match_confs.resolve(self.resolve_matcher().matcher)  # an unknown matcher fails now

    def resolve_matcher(self) -> "ReconstructConf":
        """This conf with matcher ``auto`` replaced by the features' own matcher conf."""
        from ..matching import confs as match_confs

        return dataclasses.replace(self, matcher=match_confs.matcher_for(self.matcher, self.features))


def main(conf: ReconstructConf, image_dir: str | Path, output_dir: str | Path
         ) -> pycolmap.Reconstruction | None:
    """Run the whole pipeline; returns the (geo-registered) model, or None if mapping failed.

    Images without GPS make the run fall back to exhaustive (or, for many images, sequential)
    pairs and an unregistered model without priors.
    """
    conf.check()
    conf = conf.resolve_matcher()
    image_dir = Path(image_dir)
    names = image_names(image_dir)
    output_dir = prepare_output(output_dir)
    with output_lock(output_dir):
        return _Run(conf, image_dir, output_dir, names).run()


def run(image_dir: str | Path, output_dir: str | Path, **settings) -> pycolmap.Reconstruction | None:
    """``main(ReconstructConf(**settings), image_dir, output_dir)``."""
    known = {f.name for f in dataclasses.fields(ReconstructConf)}
    unknown = set(settings) - known
    if unknown:
        raise TypeError(f"unknown reconstruct settings {sorted(unknown)}")
    if "gps_std" in settings:
        settings["gps_std"] = tuple(settings["gps_std"])
    return main(ReconstructConf(**settings), image_dir, output_dir)


class _Run:
    """One reconstruct run: the stages in order, each skipped when its inputs are unchanged."""

    def __init__(self, conf: ReconstructConf, image_dir: Path, out: Path, names: list[str]):
        from ..features.extractors import fingerprint_of

        self.conf, self.image_dir, self.out, self.names = conf, image_dir, out, names
        self.paths = {k: out / f for k, f in (("features", "features.h5"), ("pairs", "pairs.txt"),
                                               ("matches", "matches.h5"), ("database", "database.db"))}
        features = conf.features if isinstance(conf.features, str) else conf.features["output"]
        self.settings = {"features": features,
                         "feature_fingerprint": fingerprint_of(
                             conf.features if isinstance(conf.features, str) else conf.features["model"],
                             conf.max_keypoints),
                         "max_keypoints": conf.max_keypoints, "resize_max": conf.resize_max,
                         "matcher": conf.matcher if isinstance(conf.matcher, str) else conf.matcher.get("output"),
                         "pairs": conf.pairs, "num_neighbors": conf.num_neighbors,
                         "use_priors": conf.use_priors, "camera_mode": conf.camera_mode,
                         "camera_model": conf.camera_model, "gps_std_m": list(conf.gps_std),
                         "georef_vertical": conf.georef_vertical,
                         "mapper": conf.mapper,
                         "mapper_options": dict(conf.mapper_options),
                         "hold_focal": conf.hold_focal}
        if conf.overwrite:
            for p in (self.paths["pairs"], self.paths["database"]):
                p.unlink(missing_ok=True)
            shutil.rmtree(out / "sparse", ignore_errors=True)
        self._executor = None  # started when a stage first needs it (not when resumed)
        self.stages = Stages(out, self.settings)
        if conf.overwrite:
            self.stages.reset()
        old = self.stages.previous_settings
        changed = [k for k in _FEATURE_SETTINGS if k in old and old[k] != self.settings[k]]
        if changed and self.paths["features"].exists():
            raise UserError(f"{out} holds features made with other settings ("
                            + ", ".join(f"{k}={old[k]}" for k in changed)
                            + "); pass --overwrite or choose another --output")

    def executor(self):
        """The distributed executor, or None for in-process work."""
        if self.conf.executor == "local":
            return None
        if self._executor is None:
            from ..executor import get_executor

            self._executor = get_executor(self.conf.executor, self.conf.cluster)
        return self._executor

    def run(self) -> pycolmap.Reconstruction | None:
        try:
            return self._run()
        finally:
            if self._executor is not None:
                self._executor.close()

    def _run(self) -> pycolmap.Reconstruction | None:
        everyone = Survey.load(self.image_dir, self.names)
        usable = self.extract()
        survey = everyone.subset(usable)
        pairs, priors = self.plan(survey)
        self.pair(usable, survey, pairs)
        self.match()
        self.import_(survey, priors)
        key = digest(self.stages.key("import"), priors, self.conf.mapper_options,
                     *([self.conf.mapper] if self.conf.mapper != "incremental" else []),
                     *(["hold_focal"] if self.conf.hold_focal else []),
                     *([f"readout={self.conf.rolling_shutter_readout}"]
                       if self.conf.rolling_shutter_readout else []),
                     # a limit given by hand maps again (e.g. after one was reached on a busy machine)
                     *([f"time_limit={self.conf.map_time_limit}"]
                       if self.conf.map_time_limit is not None else []))
        skip = self.stages.done("map", key)
        if not skip:
            self.stages.forget("map")
        gps = {n: survey.gps.get(n) for n in self.names}  # photos without features: no fix
        rec = map_and_register(self.paths["database"], self.image_dir, self.out, gps,
                               use_priors=priors, verbose=self.conf.verbose,
                               skip_mapping=skip, vertical=self.conf.georef_vertical,
                               stages=self.stages, settings=self.settings,
                               mapper_options=self.conf.mapper_options,
                               mapper=self.conf.mapper, camera_model=self.conf.camera_model,
                               hold_focal=self.conf.hold_focal, gps_sigma_h=self.conf.gps_std[0],
                               time_limit_s=self.conf.map_time_limit, recover=self.conf.recover,
                               ortho=self.conf.ortho, ortho_gsd=self.conf.ortho_gsd,
                               rolling_shutter_readout=self.conf.rolling_shutter_readout,
                               guide=rematch.guide_for(self.conf.matcher, self.paths["features"]))
        if rec is not None:
            self.stages.mark("map", key)
        return rec

    def extract(self) -> list[str]:
        """Features of every photo; returns the photos that have them."""
        from ..features import extract

        c, path = self.conf, self.paths["features"]
        key = digest(self.names, self.settings["features"], self.settings["feature_fingerprint"],
                     c.max_keypoints, c.resize_max)
        self.stages.run("extract", key, lambda: extract.main(
            c.features, self.image_dir, path, image_list=self.names, resize_max=c.resize_max,
            max_keypoints=c.max_keypoints, device=c.device, overwrite=c.overwrite,
            executor=self.executor()),
            outputs=[path], message=f"features of {len(self.names)} images")
        # Later stages only see photos with features: one broken file must neither stop the
        # run nor (having no GPS) switch hundreds of photos to exhaustive pairs.
        have = set(h5io.list_names(path))
        usable = [n for n in self.names if n in have]
        if len(usable) < len(self.names):
            logger.warning("%d of %d images have no features and are left out (e.g. %s)",
                           len(self.names) - len(usable), len(self.names),
                           next(n for n in self.names if n not in have))
        if len(usable) < 2:
            raise UserError(f"only {len(usable)} of {len(self.names)} images in {self.image_dir} "
                            "could be read; a reconstruction needs at least 2")
        return usable

    def plan(self, survey: Survey) -> tuple[str, bool]:
        """The pair strategy and whether GPS priors are used, from what GPS the photos have."""
        from ..matching.pairs import EXHAUSTIVE_FALLBACK_MAX

        c, usable, with_gps = self.conf, survey.names, survey.with_gps
        if len(with_gps) < len(usable):
            logger.warning("%d of %d images have no GPS in EXIF%s", len(usable) - len(with_gps),
                           len(usable), " (e.g. %s)" % next(n for n in usable if n not in set(with_gps)))
        pairs = c.pairs
        # With GPS on at least two photos the GPS strategy pairs the others itself
        # (pairs.from_gps: exhaustively or sequentially), so one photo without a fix costs little.
        if pairs == "gps" and len(with_gps) < 2:
            pairs = "exhaustive" if len(usable) <= EXHAUSTIVE_FALLBACK_MAX else "sequential"
            logger.warning("Falling back to %s pairs.", pairs)
        priors = c.use_priors and len(with_gps) >= 3
        if priors:
            reason = georef.degenerate_reason(np.array(list(survey.enu.values())))
            if reason:
                logger.warning("Mapping without GPS priors: %s.", reason)
                priors = False
        elif c.use_priors and with_gps:
            logger.warning("Fewer than 3 images with GPS: no priors, no geo-registration.")
        return pairs, priors

    def pair(self, usable: list[str], survey: Survey, strategy: str) -> None:
        from ..matching import pairs as pairs_mod

        key = digest(usable, strategy, self.conf.num_neighbors)
        self.stages.run("pairs", key, lambda: pairs_mod.main(
            self.image_dir, self.paths["pairs"], strategy=strategy,
            num_neighbors=self.conf.num_neighbors, image_list=usable, gps=survey.gps),
            outputs=[self.paths["pairs"]], message=f"{strategy} pairs")

    def match(self) -> None:
        from ..matching import match as matcher
        from ..matching.pairs import read_pairs

        key = digest(self.stages.key("extract"), file_digest(self.paths["pairs"]), self.settings["matcher"])
        self.stages.run("match", key, lambda: matcher.main(
            self.conf.matcher, self.paths["pairs"], self.paths["features"], self.paths["matches"],
            device=self.conf.device, overwrite=self.conf.overwrite, executor=self.executor()),
            outputs=[self.paths["matches"]],
            message=f"{len(read_pairs(self.paths['pairs']))} pairs")
        steering = h5io.pair_attribute_counts(self.paths["matches"], "steer_power")
        if steering:  # a steered matcher: which quarter turn each pair was matched at
            self.stages.data["steering"] = {"pairs_per_power": steering}
        else:
            self.stages.data.pop("steering", None)

    def import_(self, survey: Survey, priors: bool) -> None:
        c = self.conf
        key = digest(self.stages.key("match"), c.camera_mode, list(c.gps_std) if priors else None,
                     c.camera_model, dict(database.VERIFICATION))
        if not self.stages.done("import", key, [self.paths["database"]]):
            self.stages.forget("map")
        self.stages.run("import", key, lambda: database.import_features(
            self.image_dir, self.paths["database"], self.paths["features"], self.paths["matches"],
            self.paths["pairs"], camera_mode=c.camera_mode,
            camera_model=camera_models.MAPPING_MODEL if c.camera_model == camera_models.AUTO else c.camera_model,
            gps_std=c.gps_std if priors else None, survey=survey, verbose=c.verbose),
            outputs=[self.paths["database"]],
            message="COLMAP database" + (" with GPS priors" if priors else ""))
