"""The SfM benchmark, side by side on the same photos: our pipeline against pycolmap's SIFT.

``run(images, output, BenchOptions(...))`` runs ``ours`` (``ours.run_ours``, GPS priors; also
``ours-no-priors`` with ``no_priors_too``) and ``colmap-<matching>`` (``peer``), each into
``OUTPUT/<name>/`` (model, report.json, overview.png, bench.json), then writes the comparison
to ``OUTPUT/summary.json`` and ``OUTPUT/summary.md`` (``bench.tables.sfm_summary_markdown``).
A rerun reuses every finished pipeline (and the peer's finished stages) unless ``overwrite``;
timings are those of the run that did the work.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import pycolmap

from ...atomic import write_text
from ...features import confs as feature_confs
from ...features.images import image_names
from ...matching.confs import AUTO, matcher_for
from ...sfm import exif, georef, mapping, report
from ...sfm.database import set_colmap_verbosity
from ...sfm.output_folder import prepare_output
from ..tables import sfm_summary_markdown
from .common import log, read_json
from .ours import run_ours
from .peer import PEER_MATCHING, pair_counts, peer_extract, run_peer
from .residuals import residual_pattern, residual_vectors


@dataclass
class BenchOptions:
    """Settings of ``run`` (the options of ``pipelines/bench_sfm.py``)."""

    features: str = feature_confs.DEFAULT
    matcher: str = AUTO  # our matcher conf; auto: the one reconstruct picks for the features
    peer_matching: str = "exhaustive"  # exhaustive, spatial, both or none
    no_priors_too: bool = False
    skip_ours: bool = False
    num_neighbors: int = 20
    max_keypoints: int = 4096
    resize_max: int = 1600
    device: str = "auto"
    peer_max_features: int = 8192  # COLMAP's default
    spatial_neighbors: int = 50  # COLMAP's default
    spatial_max_distance: float = 100.0  # COLMAP's default, metres
    overwrite: bool = False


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


def agreement_with_first(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Camera-centre agreement (``georef.centre_agreement``) of every geo-registered pipeline
    with the first one, by name."""
    agreement = {}
    first = Path(rows[0]["folder"]) / "sparse" / "0" if rows else None
    if first is not None and rows[0]["georegistered"] and mapping.is_complete(first):
        ref = pycolmap.Reconstruction(str(first))
        for r in rows[1:]:
            model = Path(r["folder"]) / "sparse" / "0"
            if r["georegistered"] and mapping.is_complete(model):
                a = georef.centre_agreement(ref, pycolmap.Reconstruction(str(model)))
                if a:
                    agreement[r["name"]] = a
    return agreement


def run(images: str | Path, output: str | Path, options: BenchOptions | None = None,
        command: str = "") -> dict[str, Any]:
    """Run (or resume) every pipeline, write summary.json and summary.md; return the summary.

    ``command`` is recorded in the summary. Raises ``UserError`` for a missing image folder or
    an output that cannot be written; a pipeline that fails is recorded, not raised.
    """
    o = options or BenchOptions()
    set_colmap_verbosity(False)
    names = image_names(images)
    out = prepare_output(output)
    images = Path(images).resolve()
    gps = {n: exif.read_gps(images / n) for n in names}
    # our pipeline's ENU origin is the median over these same EXIF positions
    origin = georef.enu_origin(gps)
    log(f"{len(names)} images in {images}, {sum(v is not None for v in gps.values())} "
        f"with GPS; output {out}")
    t_all = time.perf_counter()

    runs: list[tuple[str, str, dict[str, Any]]] = []   # (name, label, record)
    if not o.skip_ours:
        variants = [True] + ([False] if o.no_priors_too else [])
        our_matcher = matcher_for(o.matcher, o.features)
        for pri in variants:
            name = "ours" if pri else "ours-no-priors"
            rec = run_ours(images, out / name, o.features, pri, o.num_neighbors,
                           o.max_keypoints, o.resize_max, o.device, o.overwrite,
                           share_from=None if pri else out / "ours", matcher=our_matcher)
            matcher = "" if our_matcher == "mutual-nn" else f", {our_matcher}"
            runs.append((name, f"ours ({o.features}{matcher}, GPS pairs, "
                               f"{'GPS priors' if pri else 'no priors'})", rec))
    matchers = {"both": PEER_MATCHING, "none": ()}.get(o.peer_matching, (o.peer_matching,))
    if matchers:
        extract_dir = out / "colmap-sift-extract"
        try:
            ext = peer_extract(images, extract_dir, names, o.peer_max_features,
                               o.resize_max, o.overwrite)
        except Exception as e:  # noqa: BLE001
            log(f"colmap SIFT extraction FAILED: {type(e).__name__}: {e}")
            traceback.print_exc()
            ext = None
        for m in matchers if ext else ():
            rec = run_peer(images, out / f"colmap-{m}", extract_dir, names, m, gps, origin,
                           ext, o.spatial_neighbors, o.spatial_max_distance, o.overwrite)
            runs.append((f"colmap-{m}", f"pycolmap SIFT, {m} matching (no priors)", rec))

    rows = [summarise(n, out / n, r, label, gps) for n, label, r in runs]
    summary = {"images_dir": str(images), "num_images": len(names), "command": command,
               "enu_origin": origin, "pipelines": rows, "agreement": agreement_with_first(rows),
               "this_invocation_s": round(time.perf_counter() - t_all, 2)}
    report.write_json(out / "summary.json", summary)
    write_text(out / "summary.md", sfm_summary_markdown(summary))
    return summary
