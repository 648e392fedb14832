"""The SfM benchmark's peer: pycolmap's own SIFT pipeline, geo-registered with our code.

pycolmap's SIFT (CPU) into one database (``peer_extract``, shared by the matchers), then per
matcher (exhaustive or spatial) a copy of it matched and verified, incremental mapping (2
threads, seed 0, no priors, as ours) and ``drkf_sfm.sfm.georef`` to the same EXIF GPS in the same
local ENU frame as ours (``run_peer``). Each stage's timing is kept in the run's ``bench.json``
(``_PeerState``), so a stopped run resumes at the first unfinished stage.
"""

from __future__ import annotations

import json
import shutil
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import pycolmap

from ... import export
from ...sfm import exif, georef, mapping, reconstruct, report
from ...sfm.database import set_colmap_verbosity
from ...sfm.stages import Stages, digest
from .common import BENCH_FILE, log, read_json

PEER_MATCHING = ("exhaustive", "spatial")
# COLMAP's two-view verification minimum (TwoViewGeometryOptions.min_num_inliers).
MIN_PAIR_INLIERS = 15


class _PeerState:
    """A peer run's stages (``sfm.stages``, keyed by the run's settings: other settings start
    afresh) and its benchmark record ``bench.json`` (timings kept across resumes)."""

    def __init__(self, folder: Path, settings: Mapping[str, Any], overwrite: bool):
        self.path = folder / BENCH_FILE
        self.settings = json.loads(json.dumps(settings))
        self.key = digest(self.settings)
        folder.mkdir(parents=True, exist_ok=True)
        self.stages = Stages(folder, self.settings)
        data = {} if overwrite else read_json(self.path)
        if overwrite or data.get("settings") != self.settings:
            data = {}
            self.stages.reset()
        self.data: dict[str, Any] = data or {"settings": self.settings, "timings_s": {},
                                             "complete": False}

    def done(self, stage: str) -> bool:
        return self.stages.done(stage, self.key)

    def run(self, stage: str, fn: Callable[[], Any], what: str) -> Any:
        log(f"  [{stage}] {what}")
        with self.stages.timed(stage):
            out = fn()
        self.data["timings_s"][stage] = self.stages.timings[stage]
        log(f"  [{stage}] {self.data['timings_s'][stage]:.1f} s")
        return out

    def mark(self, stage: str) -> None:
        self.stages.mark(stage, self.key)
        self.save()

    def forget(self, *stages: str) -> None:
        self.stages.forget(*stages)

    def save(self) -> None:
        report.write_json(self.path, self.data)


def _camera_mode(image_dir: Path, names: Sequence[str]) -> pycolmap.CameraMode:
    """SINGLE when every photo has the same make/model/size/focal (as our per-camera mode)."""
    keys = set()
    for n in names:
        try:
            p = exif.camera_prior(image_dir / n)
        except (ValueError, RuntimeError):
            continue
        keys.add((*p.key, round(p.focal)))
    return pycolmap.CameraMode.SINGLE if len(keys) <= 1 else pycolmap.CameraMode.AUTO


def peer_extract(image_dir: Path, folder: Path, names: Sequence[str], max_features: int,
                 max_image_size: int, overwrite: bool) -> dict[str, Any]:
    """COLMAP SIFT (CPU) of all photos into ``folder/database.db`` (shared by the matchers)."""
    settings = {"pipeline": "colmap-sift-extract", "images": list(names),
                "max_features": max_features, "max_image_size": max_image_size}
    state = _PeerState(folder, settings, overwrite)
    db = folder / "database.db"
    if state.done("extract") and db.is_file():
        log(f"{folder.name}: SIFT extraction finished earlier, reused")
        return state.data
    folder.mkdir(parents=True, exist_ok=True)
    db.unlink(missing_ok=True)
    mode = _camera_mode(image_dir, names)
    opts = pycolmap.FeatureExtractionOptions(num_threads=2, max_image_size=max_image_size)
    opts.sift.max_num_features = max_features

    def go() -> None:
        pycolmap.Database.open(str(db)).close()
        pycolmap.extract_features(
            str(db), str(image_dir), image_names=list(names), camera_mode=mode,
            reader_options=pycolmap.ImageReaderOptions(camera_model="SIMPLE_RADIAL"),
            extraction_options=opts, device=pycolmap.Device.cpu)

    log(f"{folder.name}: pycolmap SIFT extraction (CPU), camera mode {mode.name}")
    state.run("extract", go, f"{len(names)} images")
    with pycolmap.Database.open(str(db)) as d:
        state.data["database"] = {"images": d.num_images(), "cameras": d.num_cameras(),
                                  "keypoints": d.num_keypoints(),
                                  "pose_priors": d.num_pose_priors()}
    state.mark("extract")
    return state.data


def run_peer(image_dir: Path, folder: Path, extract_dir: Path, names: Sequence[str],
             matching: str, gps: Mapping[str, georef.LLA | None], origin: georef.LLA | None,
             extract_record: Mapping[str, Any], spatial_neighbors: int,
             spatial_max_distance: float, overwrite: bool) -> dict[str, Any]:
    """pycolmap match + incremental mapping + our georef into ``folder``; its bench record."""
    settings = {"pipeline": f"colmap-{matching}", "matching": matching,
                "extract": extract_record.get("settings"),
                "spatial": ({"max_num_neighbors": spatial_neighbors,
                             "max_distance": spatial_max_distance}
                            if matching == "spatial" else None)}
    state = _PeerState(folder, settings, overwrite)
    if state.data.get("complete"):
        log(f"{folder.name}: finished earlier, reused")
        return state.data
    log(f"{folder.name}: pycolmap SIFT + {matching} matching + incremental mapping")
    folder.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    db = folder / "database.db"
    model_dir = folder / "sparse" / "0"
    state.data["timings_s"]["extract"] = extract_record["timings_s"]["extract"]
    state.data["error"] = None
    try:
        if not (state.done("match") and db.is_file()):
            # every matcher starts from the shared, freshly extracted database
            shutil.copy(extract_dir / "database.db", db)
            mopts = pycolmap.FeatureMatchingOptions(num_threads=2)
            tvg = pycolmap.TwoViewGeometryOptions()
            tvg.ransac.random_seed = 0
            if matching == "exhaustive":
                fn = lambda: pycolmap.match_exhaustive(  # noqa: E731
                    str(db), matching_options=mopts, verification_options=tvg,
                    device=pycolmap.Device.cpu)
            else:
                # uses the WGS84 pose priors that extraction (import) read from EXIF
                popts = pycolmap.SpatialPairingOptions(
                    max_num_neighbors=spatial_neighbors, max_distance=spatial_max_distance,
                    num_threads=2)
                fn = lambda: pycolmap.match_spatial(  # noqa: E731
                    str(db), matching_options=mopts, pairing_options=popts,
                    verification_options=tvg, device=pycolmap.Device.cpu)
            state.run("match", fn, f"{matching} matching + verification")
            with pycolmap.Database.open(str(db)) as d:
                state.data["database"] = {
                    "matched_pairs": d.num_matched_image_pairs(),
                    "verified_pairs": d.num_verified_image_pairs(),
                    "inlier_matches": d.num_inlier_matches()}
            pc = pair_counts(db)
            log(f"  [match] {pc['verified']} of {pc['matched']} pairs verified "
                f"(>= {MIN_PAIR_INLIERS} inliers)")
            state.forget("map")  # a new database invalidates the model
            state.mark("match")
        if state.done("map") and mapping.is_complete(model_dir):
            rec = pycolmap.Reconstruction(str(model_dir))
            log("  [map] finished earlier, reused")
        else:
            # same mapper settings as ours (2 threads, seed 0, largest model), no priors
            rec = state.run("map", lambda: mapping.run_mapping(
                db, image_dir, model_dir, use_priors=False, random_seed=0, num_threads=2,
                mapper="incremental"),
                "incremental mapping, no priors")
            set_colmap_verbosity(False)
            if rec is None:
                raise RuntimeError("incremental mapping built no model")
            state.mark("map")
        geo = state.run("georef", lambda: georef.georegister(
            rec, gps, origin=origin, max_error=reconstruct.GEOREF_MAX_ERROR),
            "our georef: robust Sim3 to EXIF GPS, local ENU")
        if geo.registered:
            mapping.write_model(rec, model_dir)
        rep = report.build_report(rec, len(names), geo, state.data["timings_s"],
                                  {"pipeline": f"pycolmap SIFT, {matching} matching"})
        report.write_json(folder / "report.json", rep)
        state.run("report", lambda: (report.write_ply(rec, folder),
                                     export.write_overview(folder, image_dir)),
                  "points.ply, overview.png")
        state.data["complete"] = True
    except Exception as e:  # noqa: BLE001 - a benchmark records a failure and goes on
        state.data["error"] = f"{type(e).__name__}: {e}"
        log(f"{folder.name}: FAILED: {state.data['error']}")
        traceback.print_exc()
        if not (folder / "report.json").is_file():
            report.write_json(folder / "report.json", report.build_report(
                None, len(names), None, state.data["timings_s"]))
    state.data["wall_s"] = round(time.perf_counter() - t_start
                                 + extract_record["timings_s"]["extract"], 2)
    state.save()
    log(f"{folder.name}: done")
    return state.data


def pair_counts(database_path: Path, min_inliers: int = MIN_PAIR_INLIERS) -> dict[str, int]:
    """Image pairs matched, and verified with at least ``min_inliers`` inlier matches.

    ``Database.num_verified_image_pairs`` also counts pairs whose verification failed
    (COLMAP stores a two-view geometry row for every tried pair), so count the inliers.
    """
    if not database_path.is_file():
        return {}
    with pycolmap.Database.open(str(database_path)) as db:
        _, counts = db.read_two_view_geometry_num_inliers()
        return {"matched": db.num_matched_image_pairs(),
                "verified": int(sum(n >= min_inliers for n in counts))}
