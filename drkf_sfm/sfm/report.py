"""What a run produced: ``report.json`` and ``points.ply``."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pycolmap

from .. import atomic
from .georef import GeoResult

logger = logging.getLogger(__name__)


def model_stats(rec: pycolmap.Reconstruction | None, num_images: int) -> dict[str, Any]:
    """Counts and errors of a model (zeros when there is none)."""
    if rec is None:
        return {"images": num_images, "registered": 0, "points3D": 0,
                "mean_track_length": 0.0, "mean_reprojection_error_px": None}
    cams = {int(cid): {"model": cam.model.name, "width": cam.width, "height": cam.height,
                       "params": [float(v) for v in cam.params]}
            for cid, cam in rec.cameras.items()}
    return {
        "images": num_images,
        "registered": rec.num_reg_images(),
        "points3D": rec.num_points3D(),
        "observations": rec.compute_num_observations(),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "mean_observations_per_image": float(rec.compute_mean_observations_per_reg_image()),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "cameras": cams,
        "unregistered_images": sorted(
            im.name for im in rec.images.values() if not im.has_pose),
    }


def build_report(rec: pycolmap.Reconstruction | None, num_images: int,
                 geo: GeoResult | None, timings: Mapping[str, Any],
                 settings: Mapping[str, Any] | None = None,
                 resumed: Sequence[str] = ()) -> dict[str, Any]:
    """The content of report.json. ``timings`` holds seconds per stage; a stage in ``resumed``
    was done by an earlier run (its time is from then, None if unknown)."""
    report = model_stats(rec, num_images)
    if geo is not None:
        report["georegistration"] = geo.to_dict()
        report["gps_residuals"] = geo.stats()
    report["timings_s"] = dict(timings)
    report["resumed_stages"] = list(resumed)
    if settings:
        report["settings"] = dict(settings)
    return report


def _plain(o: Any) -> Any:
    # numpy scalars and arrays from pycolmap -> JSON numbers and lists
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serializable")


def write_json(path: str | Path, data: Mapping[str, Any]) -> Path:
    """Write JSON atomically (temp file + rename)."""
    return atomic.write_json(path, data, indent=2, default=_plain)


def write_ply(rec: pycolmap.Reconstruction | None, output_dir: str | Path) -> Path | None:
    """``points.ply`` (the model's points in its frame) into ``output_dir``; None without a
    model. The top view, ``overview.png``, is an export (``export.figures``)."""
    if rec is None:
        return None
    path = Path(output_dir) / "points.ply"
    with atomic.atomic_path(path, ".ply") as tmp:
        rec.export_PLY(str(tmp))
    return path
