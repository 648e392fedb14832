"""Side-by-side SfM acceptance benchmark: our pipeline vs pycolmap's own SIFT pipeline.

    python pipelines/bench_sfm.py IMAGES --output OUTDIR [--features drkf]
        [--peer-matching exhaustive|spatial|both] [--no-priors-too] [--overwrite]

On the same photos, in one invocation:

* ``ours``: ``drkf_sfm.sfm.reconstruct.main`` with ``--features`` and GPS pose priors
  (``ours-no-priors`` too with ``--no-priors-too``: same features, no priors, so that the
  priors can be seen not to bend the geometry);
* ``colmap-<matching>``: pycolmap's SIFT (CPU) -> exhaustive and/or spatial matching ->
  incremental mapping (2 threads, seed 0, no priors), then geo-registered to the same EXIF GPS
  in the same local ENU frame with *our* ``drkf_sfm.sfm.georef`` code.

Each pipeline writes into ``OUTDIR/<name>/`` (model, report.json, overview.png, bench.json);
``OUTDIR/summary.json`` and ``OUTDIR/summary.md`` hold the comparison. A re-run reuses
every finished pipeline (and the peer's finished stages) unless ``--overwrite``; timings are
those of the run that did the work.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

# before torch is imported (by our extractors): busy-waiting OpenMP threads make timings
# erratic on a shared 2-core machine, and tqdm bars would flood a log file.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("TQDM_MININTERVAL", "30")

import numpy as np  # noqa: E402
import pycolmap  # noqa: E402

from drkf_sfm.errors import UserError  # noqa: E402
from drkf_sfm.sfm import exif, georef, mapping, reconstruct, report  # noqa: E402
from drkf_sfm.sfm.database import DEFAULT_CAMERA_MODEL  # noqa: E402

PEER_MATCHING = ("exhaustive", "spatial")
BENCH_FILE = "bench.json"
# Stage order in the tables (ours, then the peer's).
STAGES = ("extract", "pairs", "match", "import", "map", "georef", "report")
# Stages that ours-no-priors takes over from ours (same photos, features and pairs).
SHARED_STAGES = ("extract", "pairs", "match")
# COLMAP's two-view verification minimum (TwoViewGeometryOptions.min_num_inliers).
MIN_PAIR_INLIERS = 15
# An image whose track runs more than this off the main flight axis is at a turn.
STRIP_TURN_DEG = 60.0


def log(msg: str) -> None:
    """One progress line, timestamped (UTC), flushed at once for a log file."""
    print(f"[bench {time.strftime('%H:%M:%S', time.gmtime())}] {msg}", flush=True)


def quiet_colmap() -> None:
    """glog errors only, and no hidden glog files in the temp folder."""
    pycolmap.logging.logtostderr = True
    pycolmap.logging.minloglevel = 2


def read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


# ----------------------------------------------------------------------------------------
# GPS residual analysis (shared by all pipelines)

def residual_vectors(rec: pycolmap.Reconstruction, gps_enu: Mapping[str, np.ndarray]
                     ) -> dict[str, np.ndarray]:
    """Camera centre minus GPS (ENU metres) of every registered image with GPS."""
    out = {}
    for im in rec.images.values():
        if im.has_pose and im.name in gps_enu:
            out[im.name] = np.asarray(im.projection_center()) - gps_enu[im.name]
    return out


def flight_axis(gps_enu: Mapping[str, np.ndarray]) -> np.ndarray:
    """Unit (east, north) direction of the flight lines: the length-weighted mean heading of
    the GPS steps in capture order, modulo 180 degrees (doubled angles), so that strips
    flown both ways agree and a subset of short strips is not taken across them."""
    xy = np.array([gps_enu[n][:2] for n in sorted(gps_enu)])
    z = np.diff(xy, axis=0) @ np.array([1.0, 1j])
    a = 0.5 * np.angle(np.sum(np.abs(z) * np.exp(2j * np.angle(z))))
    return np.array([np.cos(a), np.sin(a)])


def strip_directions(gps_enu: Mapping[str, np.ndarray], axis: np.ndarray
                     ) -> dict[str, tuple[int, int]]:
    """Image name -> (strip index, direction) along ``axis``, from the GPS track in name order.

    Direction is +1/-1 for an image flown forward/backward along the main axis (central
    difference of its neighbours' positions), 0 where the track runs more than
    ``STRIP_TURN_DEG`` off the axis (a turn, or a line flown across the others); a strip is
    a run of images with one direction.
    """
    names = sorted(gps_enu)
    xy = np.array([gps_enu[n][:2] for n in names])
    out: dict[str, tuple[int, int]] = {}
    strip, last = -1, 0
    for k, n in enumerate(names):
        d = xy[min(k + 1, len(xy) - 1)] - xy[max(k - 1, 0)]
        norm = float(np.linalg.norm(d))
        along = float(d @ axis) / norm if norm > 0 else 0.0
        direction = 0 if abs(along) < np.cos(np.radians(STRIP_TURN_DEG)) else int(np.sign(along))
        if direction and direction != last:
            strip += 1
        if direction:
            last = direction
        out[n] = (strip, direction)
    return out


def residual_pattern(res: Mapping[str, np.ndarray], gps_enu: Mapping[str, np.ndarray]
                     ) -> dict[str, Any]:
    """Signed residuals along / across the main flight axis, split by strip direction.

    A GPS time lag (or a lever arm) shifts the camera centres along the track, so the
    along-axis residual flips sign between strips flown in opposite directions, while a
    bent model shows up as a trend with position. Vertical: the slope against capture order
    (caliterra's EXIF altitude drifts ~100 m).
    """
    names = sorted(n for n in res if n in gps_enu)
    if len(names) < 3:
        return {}
    axis = flight_axis(gps_enu)
    xy = np.array([gps_enu[n][:2] for n in names])
    # strips come from the whole GPS track, so unregistered images do not merge strips
    strips = strip_directions(gps_enu, axis)
    r = np.array([res[n] for n in names])
    along, across = r[:, :2] @ axis, r[:, :2] @ np.array([-axis[1], axis[0]])
    direction = np.array([strips[n][1] for n in names])
    out: dict[str, Any] = {
        "num_strips": len({strips[n][0] for n in names if strips[n][1]}),
        "off_axis_images": int((direction == 0).sum()),
        "main_axis_enu": [float(axis[0]), float(axis[1])]}
    for key, mask in (("forward", direction > 0), ("backward", direction < 0)):
        if mask.any():
            out[key] = {"images": int(mask.sum()),
                        "along_median_m": float(np.median(along[mask])),
                        "across_median_m": float(np.median(across[mask]))}
    order = np.arange(len(names), dtype=np.float64)
    out["vertical_slope_m_per_image"] = float(np.polyfit(order, r[:, 2], 1)[0])
    out["per_image"] = {n: {"strip": strips[n][0], "direction": strips[n][1],
                            "along_m": float(a), "across_m": float(c), "up_m": float(u)}
                        for n, a, c, u in zip(names, along, across, r[:, 2])}
    return out


# ----------------------------------------------------------------------------------------
# Pipelines

def _finished(folder: Path, settings: Mapping[str, Any]) -> dict[str, Any] | None:
    """The bench record of a finished run with the same settings, else None."""
    rec = read_json(folder / BENCH_FILE)
    if rec.get("complete") and rec.get("settings") == json.loads(json.dumps(settings)):
        return rec
    return None


def run_ours(image_dir: Path, folder: Path, features: str, use_priors: bool,
             num_neighbors: int, max_keypoints: int, resize_max: int, device: str,
             overwrite: bool, share_from: Path | None = None) -> dict[str, Any]:
    """Our pipeline into ``folder``; returns its bench record (resumed if finished).

    ``share_from``: a finished run of ours on the same photos and features whose features,
    pairs and matches are copied in first, so that only import and mapping run again.
    """
    from drkf_sfm.features.extractors import fingerprint_of

    # the fingerprint (weights digest) so that retrained weights are not "finished earlier"
    settings = {"pipeline": "ours", "features": features,
                "feature_fingerprint": fingerprint_of(features, max_keypoints),
                "use_priors": use_priors,
                "pairs": "gps", "num_neighbors": num_neighbors,
                "max_keypoints": max_keypoints, "resize_max": resize_max,
                "camera_model": DEFAULT_CAMERA_MODEL}
    done = None if overwrite else _finished(folder, settings)
    if done:
        log(f"{folder.name}: finished earlier, reused ({done['wall_s']:.0f} s then)")
        return done
    log(f"{folder.name}: drkf_sfm reconstruct, features={features}, "
        f"priors={'on' if use_priors else 'off'}")
    if overwrite and share_from is not None:
        shutil.rmtree(folder, ignore_errors=True)
        overwrite = False   # the shared files are fresh; main(overwrite) would redo them
    folder.mkdir(parents=True, exist_ok=True)
    (folder / BENCH_FILE).unlink(missing_ok=True)
    shared = share_from is not None and _share(share_from, folder)
    t0 = time.perf_counter()
    error = None
    try:
        reconstruct.main(image_dir, folder, features=features, pairs="gps",
                         num_neighbors=num_neighbors, max_keypoints=max_keypoints,
                         resize_max=resize_max, device=device, use_priors=use_priors,
                         overwrite=overwrite)
    except Exception as e:  # noqa: BLE001 - a benchmark records a failure and goes on
        error = f"{type(e).__name__}: {e}"
        log(f"{folder.name}: FAILED: {error}")
        if not isinstance(e, UserError):
            traceback.print_exc()
    wall = time.perf_counter() - t0
    rep = read_json(folder / "report.json")
    timings = dict(rep.get("timings_s", {}))
    if shared:
        timings.update({k: f"from {share_from.name}" for k in SHARED_STAGES
                        if k in timings and not isinstance(timings[k], (int, float))})
    record = {"complete": error is None and bool(rep), "settings": settings,
              "wall_s": round(wall, 2), "timings_s": timings, "error": error,
              "shared_from": share_from.name if shared else None}
    report.write_json(folder / BENCH_FILE, record)
    log(f"{folder.name}: done in {wall:.0f} s")
    return record


def _share(src: Path, dst: Path) -> bool:
    """Copy a finished run's features, pairs and matches (and their state) into ``dst``.

    reconstruct's own resume (state.json digests of names, features and pairs) then skips
    those stages; import and map are forgotten so that they run with the new priors setting.
    """
    if not read_json(src / BENCH_FILE).get("complete"):
        return False
    files = ("features.h5", "pairs.txt", "matches.h5")
    if not all((src / f).is_file() for f in files) or (dst / "features.h5").exists():
        return False
    for f in files:
        shutil.copy2(src / f, dst / f)
    state = read_json(src / "state.json")
    for k in ("import", "map"):
        state.pop(k, None)
    report.write_json(dst / "state.json", state)
    log(f"{dst.name}: features, pairs and matches copied from {src.name}")
    return True


class _PeerState:
    """``bench.json`` of a peer run: per finished stage, its timing (kept across resumes)."""

    def __init__(self, folder: Path, settings: Mapping[str, Any], overwrite: bool):
        self.path = folder / BENCH_FILE
        self.settings = json.loads(json.dumps(settings))
        data = {} if overwrite else read_json(self.path)
        if data.get("settings") != self.settings:
            data = {}
        self.data: dict[str, Any] = data or {"settings": self.settings, "timings_s": {},
                                             "done": [], "complete": False}

    def done(self, stage: str) -> bool:
        return stage in self.data["done"]

    def run(self, stage: str, fn: Callable[[], Any], what: str) -> Any:
        log(f"  [{stage}] {what}")
        t0 = time.perf_counter()
        out = fn()
        self.data["timings_s"][stage] = round(time.perf_counter() - t0, 2)
        log(f"  [{stage}] {self.data['timings_s'][stage]:.1f} s")
        return out

    def mark(self, stage: str) -> None:
        if stage not in self.data["done"]:
            self.data["done"].append(stage)
        self.save()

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
            state.data["done"] = ["match"]   # a new database invalidates the model
            state.mark("match")
        if state.done("map") and mapping.is_complete(model_dir):
            rec = pycolmap.Reconstruction(str(model_dir))
            log("  [map] finished earlier, reused")
        else:
            # same mapper settings as ours (2 threads, seed 0, largest model), no priors
            rec = state.run("map", lambda: mapping.run_mapping(
                db, image_dir, model_dir, use_priors=False, random_seed=0, num_threads=2),
                "incremental mapping, no priors")
            quiet_colmap()
            if rec is None:
                raise RuntimeError("incremental mapping built no model")
            state.mark("map")
        geo = state.run("georef", lambda: georef.georegister(
            rec, gps, origin=origin, max_error=reconstruct.GEOREF_MAX_ERROR),
            "our georef: robust Sim3 to EXIF GPS, local ENU")
        if geo.registered:
            mapping.write_model(rec, model_dir)
        state.run("report", lambda: report.write_figures(rec, geo, folder),
                  "overview.png, points.ply")
        rep = report.build_report(rec, len(names), geo, state.data["timings_s"],
                                  {"pipeline": f"pycolmap SIFT, {matching} matching"})
        report.write_json(folder / "report.json", rep)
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


# ----------------------------------------------------------------------------------------
# Summary

def summarise(name: str, folder: Path, record: Mapping[str, Any], label: str,
              gps: Mapping[str, georef.LLA | None]) -> dict[str, Any]:
    """One row of summary.json from a pipeline's report.json, model and bench record."""
    rep = read_json(folder / "report.json")
    res = rep.get("gps_residuals") or {}
    geo = rep.get("georegistration") or {}
    row: dict[str, Any] = {
        "name": name, "label": label, "folder": str(folder),
        "complete": bool(record.get("complete")), "error": record.get("error"),
        "images": rep.get("images", len(gps)), "registered": rep.get("registered", 0),
        "points3D": rep.get("points3D", 0),
        "mean_track_length": rep.get("mean_track_length"),
        "mean_reprojection_error_px": rep.get("mean_reprojection_error_px"),
        "georegistered": bool(geo.get("registered")),
        "georef_inliers": geo.get("num_inliers"),
        "georef_vertical": geo.get("vertical"),
        "gps_h_median_m": res.get("horizontal_m", {}).get("median"),
        "gps_h_max_m": res.get("horizontal_m", {}).get("max"),
        "gps_v_median_m": res.get("vertical_m", {}).get("median"),
        "timings_s": record.get("timings_s") or rep.get("timings_s", {}),
        "wall_s": record.get("wall_s"),
        "unregistered_images": rep.get("unregistered_images", []),  # completed below
        "origin": geo.get("origin"),
        "pairs": pair_counts(folder / "database.db"),
    }
    if row["registered"] and row["images"]:
        names_in_model = set()
        model = folder / "sparse" / "0"
        if mapping.is_complete(model) and row["georegistered"] and geo.get("origin"):
            rec = pycolmap.Reconstruction(str(model))
            names_in_model = {im.name for im in rec.images.values()}
            o = geo["origin"]
            gps_enu = georef.to_enu(gps, (o["lat"], o["lon"], o["alt"]))
            row["residual_pattern"] = residual_pattern(residual_vectors(rec, gps_enu), gps_enu)
        # images the mapper never saw at all (e.g. no features) count as unregistered too
        row["unregistered_images"] = sorted(
            set(row["unregistered_images"])
            | {n for n in gps if names_in_model and n not in names_in_model})
    return row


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


def _f(v: Any, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def _stages(t: Mapping[str, Any]) -> str:
    parts = []
    for s in STAGES:
        if s in t:
            v = t[s]
            if v is not None:
                parts.append(f"{s} {v:.0f}" if isinstance(v, (int, float)) else f"{s} ({v})")
    return ", ".join(parts) or "-"


def markdown(summary: Mapping[str, Any]) -> str:
    """summary.md: the main table, the GPS residual pattern and the model agreement."""
    rows = summary["pipelines"]
    lines = [f"# SfM benchmark: {summary['images_dir']} ({summary['num_images']} images)", "",
             "| pipeline | registered | pairs verified / matched | 3D points | track length "
             "| reproj. error (px) | GPS h median / max (m) | GPS v median (m) "
             "| time per stage (s) | total (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        note = "" if r["complete"] else " **FAILED**"
        pc = r.get("pairs") or {}
        pairs = f"{pc['verified']} / {pc['matched']}" if pc else "-"
        lines.append(
            f"| {r['label']}{note} | {r['registered']}/{r['images']} | {pairs} | {r['points3D']} "
            f"| {_f(r['mean_track_length'])} | {_f(r['mean_reprojection_error_px'], '.3f')} "
            f"| {_f(r['gps_h_median_m'], '.1f')} / {_f(r['gps_h_max_m'], '.1f')} "
            f"| {_f(r['gps_v_median_m'], '.1f')} | {_stages(r['timings_s'])} "
            f"| {_f(r['wall_s'], '.0f')} |")
    lines += ["", "GPS residual (camera centre - EXIF GPS, m) along / across the main flight "
              "axis, median per strip direction; vertical slope against capture order:", "",
              "| pipeline | strips (off-axis images) | forward: along / across "
              "| backward: along / across | vertical slope (m/image) | georef |",
              "|---|---|---|---|---|---|"]
    for r in rows:
        p = r.get("residual_pattern") or {}
        if not p:
            lines.append(f"| {r['label']} | - | - | - | - | "
                         f"{'not registered' if not r['georegistered'] else '-'} |")
            continue
        fb = [f"{_f(p[k]['along_median_m'], '+.1f')} / {_f(p[k]['across_median_m'], '+.1f')}"
              if k in p else "-" for k in ("forward", "backward")]
        lines.append(f"| {r['label']} | {p['num_strips']} ({p['off_axis_images']}) "
                     f"| {fb[0]} | {fb[1]} "
                     f"| {_f(p['vertical_slope_m_per_image'], '+.3f')} "
                     f"| {r['georef_inliers']} inliers, {r['georef_vertical'] or '-'} |")
    if summary.get("agreement"):
        lines += ["", f"Camera-centre agreement with `{rows[0]['label']}` after a "
                  "least-squares Sim3 (m):", "",
                  "| pipeline | common images | median | max | RMS | scale |",
                  "|---|---|---|---|---|---|"]
        for name, a in summary["agreement"].items():
            label = next(r["label"] for r in rows if r["name"] == name)
            lines.append(f"| {label} | {a['common_images']} | {a['median_m']:.2f} "
                         f"| {a['max_m']:.2f} | {a['rms_m']:.2f} | {a['scale']:.4f} |")
    notes = []
    for r in rows:
        if r["error"]:
            notes.append(f"- {r['label']}: {r['error']}")
        if r["unregistered_images"]:
            u = r["unregistered_images"]
            notes.append(f"- {r['label']}: {len(u)} unregistered: "
                         + ", ".join(u[:20]) + (" ..." if len(u) > 20 else ""))
    origins = {json.dumps(r["origin"], sort_keys=True) for r in rows if r["origin"]}
    if len(origins) > 1:
        notes.append("- WARNING: the pipelines were registered in different ENU origins")
    if notes:
        lines += ["", "Notes:", ""] + notes
    lines += ["", f"Command: `{summary['command']}`", ""]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("images", type=Path, help="folder of photos (with EXIF GPS)")
    p.add_argument("--output", "-o", type=Path, required=True, help="benchmark output folder")
    p.add_argument("--features", default="drkf", help="our feature conf (default drkf)")
    p.add_argument("--peer-matching", choices=(*PEER_MATCHING, "both", "none"),
                   default="exhaustive", help="pycolmap matching of the peer (default "
                   "%(default)s; 'none' runs no peer)")
    p.add_argument("--no-priors-too", action="store_true",
                   help="also run our pipeline without GPS priors")
    p.add_argument("--skip-ours", action="store_true",
                   help="run only the peer(s) now (a later run without it adds ours)")
    p.add_argument("--num-neighbors", type=int, default=20, help="our GPS pairs")
    p.add_argument("--max-keypoints", type=int, default=4096, help="our keypoints")
    p.add_argument("--resize-max", type=int, default=1600)
    p.add_argument("--device", default="auto", help="our extraction/matching device")
    p.add_argument("--peer-max-features", type=int, default=8192,
                   help="COLMAP SIFT features per image (default: COLMAP's %(default)s)")
    p.add_argument("--spatial-neighbors", type=int, default=50,
                   help="spatial matching neighbours (default: COLMAP's %(default)s)")
    p.add_argument("--spatial-max-distance", type=float, default=100.0,
                   help="spatial matching radius in m (default: COLMAP's %(default)s)")
    p.add_argument("--overwrite", action="store_true", help="redo every pipeline")
    args = p.parse_args(argv)

    logging.basicConfig(level=logging.INFO, format="  %(name)s: %(message)s")
    for noisy in ("matplotlib", "PIL", "h5py"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    quiet_colmap()
    try:
        names = reconstruct.image_names(args.images)
        out = reconstruct.prepare_output(args.output)
    except UserError as e:
        print(f"bench_sfm: error: {e}", file=sys.stderr)
        return 2
    images = args.images.resolve()
    gps = {n: exif.read_gps(images / n) for n in names}
    # our pipeline's ENU origin is the median over these same EXIF positions
    origin = georef.enu_origin(gps)
    log(f"{len(names)} images in {images}, {sum(v is not None for v in gps.values())} "
        f"with GPS; output {out}")
    t_all = time.perf_counter()

    runs: list[tuple[str, str, dict[str, Any]]] = []   # (name, label, record)
    if not args.skip_ours:
        variants = [True] + ([False] if args.no_priors_too else [])
        for pri in variants:
            name = "ours" if pri else "ours-no-priors"
            rec = run_ours(images, out / name, args.features, pri, args.num_neighbors,
                           args.max_keypoints, args.resize_max, args.device, args.overwrite,
                           share_from=None if pri else out / "ours")
            runs.append((name, f"ours ({args.features}, GPS pairs, "
                               f"{'GPS priors' if pri else 'no priors'})", rec))
    matchers = {"both": PEER_MATCHING, "none": ()}.get(args.peer_matching,
                                                       (args.peer_matching,))
    if matchers:
        extract_dir = out / "colmap-sift-extract"
        try:
            ext = peer_extract(images, extract_dir, names, args.peer_max_features,
                               args.resize_max, args.overwrite)
        except Exception as e:  # noqa: BLE001
            log(f"colmap SIFT extraction FAILED: {type(e).__name__}: {e}")
            traceback.print_exc()
            ext = None
        for m in matchers if ext else ():
            rec = run_peer(images, out / f"colmap-{m}", extract_dir, names, m, gps, origin,
                           ext, args.spatial_neighbors, args.spatial_max_distance,
                           args.overwrite)
            runs.append((f"colmap-{m}", f"pycolmap SIFT, {m} matching (no priors)", rec))

    rows = [summarise(n, out / n, r, label, gps) for n, label, r in runs]
    agreement = {}
    first = out / rows[0]["name"] / "sparse" / "0" if rows else None
    if first is not None and rows[0]["georegistered"] and mapping.is_complete(first):
        ref = pycolmap.Reconstruction(str(first))
        for r in rows[1:]:
            model = Path(r["folder"]) / "sparse" / "0"
            if r["georegistered"] and mapping.is_complete(model):
                a = georef.centre_agreement(ref, pycolmap.Reconstruction(str(model)))
                if a:
                    agreement[r["name"]] = a
    summary = {"images_dir": str(images), "num_images": len(names),
               "command": " ".join(["python", *sys.argv] if argv is None
                                   else ["bench_sfm.main", *argv]),
               "enu_origin": origin, "pipelines": rows, "agreement": agreement,
               "this_invocation_s": round(time.perf_counter() - t_all, 2)}
    report.write_json(out / "summary.json", summary)
    md = markdown(summary)
    (out / "summary.md").write_text(md)
    print(md)
    log(f"summary: {out / 'summary.md'} ({summary['this_invocation_s']:.0f} s this run)")
    return 0 if rows and all(r["complete"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
