"""Survey outputs for the tools surveyors use, made from a ``reconstruct`` output folder.

``write_all(OUT)`` reads the model, report.json, database and the photos' EXIF and writes
``points.laz`` / ``points.las`` (georeferenced, map CRS), ``cameras.geojson``, ``cameras.kml``,
``overview.png``, the surface model ``dsm.tif`` and ``orthophoto.tif`` (``ortho``) and
``report.html`` beside them, then logs every output file of the folder. Called at the end
of ``reconstruct`` / ``map`` and by ``drkf-sfm export``. See docs/outputs.md.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Callable

import numpy as np

from .. import atomic
from ..errors import NotBuildable, UserError

logger = logging.getLogger(__name__)

STATE_NAME = "export.json"
# Every file or folder a run can leave in OUT, in the order they are listed (docs/outputs.md).
OUTPUT_FILES = ("sparse/0", "orthophoto.tif", "dsm.tif", "points.laz", "points.las", "points.ply",
                "cameras.geojson", "cameras.kml", "report.json", "report.html", "overview.png",
                "database.db",
                "features.h5", "matches.h5", "pairs.txt", "state.json", STATE_NAME,
                "sparse/models")


def _previous(output_dir: Path) -> dict:
    try:
        return json.loads((output_dir / STATE_NAME).read_text())
    except (OSError, ValueError):
        return {}


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return path.stat().st_size


def _log_failure(what: str, e: Exception) -> None:
    # a user's mistake, or an output the model does not allow, is one line; anything else is
    # a bug: keep its traceback
    if isinstance(e, (UserError, NotBuildable)):
        logger.error("[export] %s: %s", what, e)
    else:
        logger.exception("[export] %s", what)


def list_outputs(output_dir: str | Path) -> list[str]:
    """The known output files present in ``output_dir`` (relative names)."""
    output_dir = Path(output_dir)
    return [n for n in OUTPUT_FILES if (output_dir / n).exists()]


def log_outputs(output_dir: str | Path) -> None:
    """Log every output file of the folder with its size."""
    output_dir = Path(output_dir)
    names = list_outputs(output_dir)
    logger.info("[outputs] %s:", output_dir)
    for n in names:
        logger.info("  %-16s %9.1f kB", n + ("/" if (output_dir / n).is_dir() else ""),
                    _size(output_dir / n) / 1e3)


def _record_left_out(output_dir: Path, survey, line: str) -> None:
    """report.json gets why each left-out photo was left out, and the one-line diagnosis."""
    path = output_dir / "report.json"
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError):
        return
    report["left_out"] = {p.name: p.why for p in survey.photos if not p.registered}
    report["diagnosis"] = line
    atomic.write_json(path, report, indent=2)


def write_all(output_dir: str | Path, image_dir: str | Path | None = None,
              crs: str | None = None, strict: bool = False, ortho: bool | None = None,
              ortho_gsd: float | None = None) -> list[Path]:
    """Write every export of a reconstruct output folder; returns the files written.

    ``image_dir``: the photos (EXIF GPS); None takes the folder the last export used.
    ``crs``: map CRS (``EPSG:XXXX``); None keeps a CRS asked for at the last export, else the
    survey's UTM zone. With ``strict`` False (inside ``reconstruct``) a failing export is
    logged and skipped, so a finished reconstruction is never lost to it; ``strict`` raises.
    ``ortho``: write dsm.tif and orthophoto.tif (None: as the last export, else yes);
    ``ortho_gsd``: the orthophoto's pixel in map units (None: the photos' own).
    """
    from . import figures, geojson, html_report, kml, las, survey as survey_mod

    output_dir = Path(output_dir)
    prev = _previous(output_dir)
    if image_dir is None and prev.get("image_dir"):
        image_dir = Path(prev["image_dir"])
        if not image_dir.is_dir():
            logger.warning("The photo folder of the last export, %s, is gone: exporting without "
                           "EXIF GPS (pass --images).", image_dir)
            image_dir = None
    requested = crs if crs is not None else prev.get("crs_requested")
    try:
        survey = survey_mod.load(output_dir, image_dir, requested)
    except Exception as e:
        if strict:
            raise
        _log_failure(f"could not read {output_dir} back; no exports written", e)
        return []

    written: list[Path] = []
    _record_left_out(output_dir, survey, survey_mod.diagnosis(survey))

    def attempt(label: str, fn: Callable[[], Path | None]) -> None:
        logger.info("[export] %s", label)
        try:
            path = fn()
        except Exception as e:
            if strict:
                raise
            _log_failure(f"{label} failed; the other outputs are unaffected", e)
            return
        if path is not None:
            written.append(path)

    attempt("point cloud (LAS)", lambda: las.write(survey))
    attempt("cameras (GeoJSON)", lambda: geojson.write(survey))
    attempt("cameras (KML)", lambda: kml.write(survey))
    attempt("top view (PNG)", lambda: figures.write_overview(survey))
    ortho = prev.get("ortho", True) if ortho is None else ortho
    ortho_info: dict = {}
    if ortho:
        attempt("surface model and orthophoto (GeoTIFF)",
                lambda: _ortho(survey, ortho_gsd or prev.get("ortho_gsd"), ortho_info, written))
    state = {"image_dir": str(Path(image_dir).resolve()) if image_dir else None,
             "crs_requested": requested, "ortho": ortho, "ortho_gsd": ortho_gsd or prev.get("ortho_gsd"),
             **({"orthophoto": ortho_info} if ortho_info else {}),
             "crs": survey.frame.crs_name if survey.frame is not None else None,
             "files": [p.name for p in written] + [html_report.NAME]}
    atomic.write_json(output_dir / STATE_NAME, state)
    files = [n for n in list_outputs(output_dir) if n != "sparse/models"] + [html_report.NAME]
    attempt("quality report (HTML)",
            lambda: html_report.write(survey, sorted(set(files), key=files.index)))
    log_outputs(output_dir)
    return written


def _ortho(survey, gsd: float | None, info: dict, written: list[Path]) -> Path | None:
    """dsm.tif, then orthophoto.tif on it; ``info`` gets what they were made of."""
    import time

    from . import dsm, orthophoto

    if survey.rec is None or survey.frame is None:
        logger.info("[export] no surface model or orthophoto: the model is not geo-registered")
        return None
    if survey.image_dir is None:
        logger.warning("[export] no orthophoto: the photo folder is not known (pass --images)")
        return None
    t0 = time.perf_counter()
    ground = float(np.median([p.xyz[2] for p in survey.rec.points3D.values()]))
    surface = dsm.build(survey, orthophoto.survey_gsd(survey, ground))
    written.append(dsm.write(surface, survey.output_dir / dsm.NAME))
    path, made = orthophoto.write(survey, surface, survey.output_dir / orthophoto.NAME, gsd)
    info.update(made, dsm_cell_m=round(surface.cell, 3), dsm_smoothing_m=round(surface.smoothing_m, 2),
                seconds=round(time.perf_counter() - t0, 1))
    return path


def write_overview(output_dir: str | Path, image_dir: str | Path | None = None) -> Path:
    """Only ``overview.png`` (the top view) of a folder with a model and report.json."""
    from . import figures, survey as survey_mod
    return figures.write_overview(survey_mod.load(output_dir, image_dir))
