"""What a run produced: ``report.json``, ``overview.png`` (top view) and ``points.ply``."""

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


def plot_overview(rec: pycolmap.Reconstruction | None, geo: GeoResult | None,
                  path: str | Path, max_points: int = 20000) -> Path:
    """Top view: sparse points, camera centres, GPS positions and the residual between them."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..export.survey import focus_box, in_box

    fig, ax = plt.subplots(figsize=(8, 8), dpi=100)
    centres = {} if rec is None else {
        im.name: im.projection_center() for im in rec.images.values() if im.has_pose}
    gps = geo.gps_enu if (geo is not None and geo.registered) else {}
    box = focus_box(np.array([*centres.values(), *gps.values()]).reshape(-1, 3))
    if rec is not None and rec.num_points3D():
        xyz = np.array([p.xyz for p in rec.points3D.values()])
        xyz = xyz[in_box(xyz, box)]
        if len(xyz) > max_points:
            xyz = xyz[np.random.default_rng(0).choice(len(xyz), max_points, replace=False)]
        ax.scatter(xyz[:, 0], xyz[:, 1], s=0.5, c="0.6", label="sparse points", rasterized=True)
    for name, c in centres.items():
        if name in gps:
            g = gps[name]
            ax.plot([c[0], g[0]], [c[1], g[1]], "r-", lw=1)
    if gps:
        g = np.array(list(gps.values()))
        ax.scatter(g[:, 0], g[:, 1], marker="x", c="tab:red", s=30, label="GPS (EXIF)")
    if centres:
        c = np.array(list(centres.values()))
        ax.scatter(c[:, 0], c[:, 1], marker="o", c="tab:blue", s=20, label="camera centres")
    if geo is not None and geo.registered and geo.origin:
        lat, lon, alt = geo.origin
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        stats = geo.stats()
        h = stats.get("horizontal_m", {}).get("median", float("nan"))
        ax.set_title(f"local ENU at {lat:.6f}, {lon:.6f}, {alt:.1f} m (WGS84); "
                     f"median GPS residual {h:.1f} m", fontsize=9)
    else:
        ax.set_xlabel("x (model units)")
        ax.set_ylabel("y (model units)")
        ax.set_title("not geo-registered: arbitrary frame", fontsize=9)
    ax.set_aspect("equal", adjustable="datalim")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    with atomic.atomic_path(path, ".png") as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return path


def write_figures(rec: pycolmap.Reconstruction | None, geo: GeoResult | None,
                  output_dir: str | Path) -> None:
    """overview.png and (with a model) points.ply into ``output_dir``."""
    output_dir = Path(output_dir)
    if rec is not None:
        with atomic.atomic_path(output_dir / "points.ply", ".ply") as tmp:
            rec.export_PLY(str(tmp))
    plot_overview(rec, geo, output_dir / "overview.png")
