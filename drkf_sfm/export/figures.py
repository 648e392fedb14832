"""The report's figures (matplotlib, PNG) as base64 strings to inline in report.html, and the
top view as ``overview.png``.

PNG rather than SVG: the top view and pair graph have thousands of marks (an SVG of them is
megabytes), and a PNG ``data:`` URI holds no external reference at all.
"""

from __future__ import annotations

import base64
import io
from pathlib import Path
from typing import Any

import numpy as np

from .. import atomic
from .survey import Survey, in_box, point_arrays, survey_box

MAX_PLOT_POINTS = 20000


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _png_bytes(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    _plt().close(fig)
    return buf.getvalue()


def _png(fig: Any) -> str:
    return base64.b64encode(_png_bytes(fig)).decode("ascii")


def _gps_enu(survey: Survey) -> dict[str, np.ndarray]:
    return {p.name: p.gps_enu for p in survey.photos if p.gps_enu is not None}


def _xy(survey: Survey) -> dict[str, np.ndarray]:
    """A 2D position per photo for maps: camera centre, else GPS (ENU), when known."""
    out = {n: g[:2] for n, g in _gps_enu(survey).items()}
    for p in survey.photos:
        if p.centre_enu is not None:
            out[p.name] = p.centre_enu[:2]
    return out


def _labels(ax: Any, survey: Survey) -> None:
    if survey.frame is not None:
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
    else:
        ax.set_xlabel("x (model units)")
        ax.set_ylabel("y (model units)")
    ax.set_aspect("equal", adjustable="datalim")


def _top_view_title(survey: Survey) -> str:
    geo = survey.report.get("georegistration", {})
    origin = geo.get("origin") if survey.frame is not None else None
    if not origin:
        return "top view: cameras and sparse points (not geo-registered: arbitrary frame)"
    median = survey.report.get("gps_residuals", {}).get("horizontal_m", {}).get("median")
    res = f"; median GPS residual {median:.1f} m" if median is not None else ""
    return (f"top view: cameras, EXIF GPS and residuals{res}\nlocal ENU at "
            f"{origin['lat']:.6f}, {origin['lon']:.6f}, {origin['alt']:.1f} m (WGS84)")


def _top_view_figure(survey: Survey) -> Any:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 7))
    gps = _gps_enu(survey)
    reg = [p for p in survey.photos if p.centre_enu is not None]
    box = survey_box(survey)
    if survey.rec is not None and survey.rec.num_points3D():
        xyz = point_arrays(survey.rec)["xyz"]
        xyz = xyz[in_box(xyz, box)]
        if len(xyz) > MAX_PLOT_POINTS:
            xyz = xyz[np.random.default_rng(0).choice(len(xyz), MAX_PLOT_POINTS, replace=False)]
        ax.scatter(xyz[:, 0], xyz[:, 1], s=0.4, c="0.7", rasterized=True, label="sparse points")
    if reg and gps:
        pairs = [(p.centre_enu, gps[p.name]) for p in reg if p.name in gps]
        if pairs:
            c, g = np.array([a for a, _ in pairs]), np.array([b for _, b in pairs])
            ax.quiver(c[:, 0], c[:, 1], g[:, 0] - c[:, 0], g[:, 1] - c[:, 1], angles="xy",
                      scale_units="xy", scale=1, color="tab:red", width=0.003,
                      label="residual (camera to GPS)")
    if gps:
        g = np.array(list(gps.values()))
        ax.scatter(g[:, 0], g[:, 1], marker="x", c="tab:red", s=25, label="EXIF GPS")
    if reg:
        c = np.array([p.centre_enu for p in reg])
        ax.scatter(c[:, 0], c[:, 1], c="tab:blue", s=18, label="camera centres")
    lost = [gps[p.name] for p in survey.photos if not p.registered and p.name in gps]
    if lost:
        lo = np.array(lost)
        ax.scatter(lo[:, 0], lo[:, 1], marker="s", facecolors="none", edgecolors="k", s=40,
                   label="not registered (GPS)")
    _labels(ax, survey)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    ax.set_title(_top_view_title(survey), fontsize=9)
    fig.tight_layout()
    return fig


def top_view(survey: Survey) -> str:
    """Cameras against their GPS with the residual vectors, over the sparse points."""
    return _png(_top_view_figure(survey))


def orthophoto_view(survey: Survey, max_side: int = 1100) -> str | None:
    """The orthophoto (read from its overviews) with the camera centres and GPS over it, in
    map coordinates; None when there is none."""
    path = survey.output_dir / "orthophoto.tif"
    if not path.is_file() or survey.frame is None:
        return None
    import rasterio

    with rasterio.open(path) as src:
        f = max(1.0, max(src.width, src.height) / max_side)
        rgba = src.read(out_shape=(4, max(1, int(src.height / f)), max(1, int(src.width / f))))
        b = src.bounds
    img = np.moveaxis(rgba, 0, -1)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 8 * img.shape[0] / max(img.shape[1], 1) + 0.6))
    ax.imshow(img, extent=(b.left, b.right, b.bottom, b.top), interpolation="bilinear")
    reg = [p for p in survey.photos if p.centre_lla is not None]
    if reg:
        c = survey.frame.lla_to_map(np.array([p.centre_lla for p in reg]))
        ax.scatter(c[:, 0], c[:, 1], c="tab:blue", s=14, edgecolors="white", linewidths=0.5,
                   label="camera centres")
    gps = [p.gps for p in survey.photos if p.gps is not None]
    if gps:
        g = survey.frame.lla_to_map(np.array(gps, dtype=float))
        ax.scatter(g[:, 0], g[:, 1], marker="x", c="tab:red", s=16, label="EXIF GPS")
    ax.set_xlabel(f"easting ({survey.frame.crs_name})")
    ax.set_ylabel("northing")
    ax.ticklabel_format(useOffset=False, style="plain")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return _png(fig)


def write_overview(survey: Survey) -> Path:
    """The top view as ``overview.png`` in the survey's output folder (atomic)."""
    path = survey.output_dir / "overview.png"
    data = _png_bytes(_top_view_figure(survey))
    with atomic.atomic_path(path, ".png") as tmp:
        Path(tmp).write_bytes(data)
    return path


def histograms(survey: Survey) -> str | None:
    """Per-point reprojection error and track length; None without points."""
    if survey.rec is None or not survey.rec.num_points3D():
        return None
    pts = point_arrays(survey.rec)
    plt = _plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    err = pts["error"]
    a.hist(err, bins=np.linspace(0, max(float(np.percentile(err, 99.5)), 1e-3), 40),
           color="tab:blue")
    a.axvline(float(err.mean()), color="k", ls="--", lw=1, label=f"mean {err.mean():.2f} px")
    a.set_xlabel("mean reprojection error of the point (px)")
    a.set_ylabel("points")
    a.legend(fontsize=8)
    tl = pts["track_length"].astype(int)
    edges = np.arange(1.5, min(int(tl.max()), 40) + 1.5)
    b.hist(np.minimum(tl, 40), bins=edges, color="tab:green")
    from matplotlib.ticker import MaxNLocator
    b.xaxis.set_major_locator(MaxNLocator(integer=True))
    b.set_xlabel("track length (photos per point, 40 = 40 or more)")
    b.set_ylabel("points")
    fig.tight_layout()
    return _png(fig)


def per_photo(survey: Survey) -> str | None:
    """Keypoints, verified matches and observations per photo (bars)."""
    if not survey.photos:
        return None
    plt = _plt()
    n = len(survey.photos)
    fig, ax = plt.subplots(figsize=(min(max(8, 0.18 * n + 2), 24), 4))
    x = np.arange(n)
    kp = [p.keypoints or 0 for p in survey.photos]
    vm = [p.verified_matches for p in survey.photos]
    ob = [p.observations for p in survey.photos]
    w = 0.28
    ax.bar(x - w, kp, w, label="keypoints", color="0.6")
    ax.bar(x, vm, w, label="verified matches (all pairs)", color="tab:blue")
    ax.bar(x + w, ob, w, label="observations in the model", color="tab:green")
    for k, p in enumerate(survey.photos):
        if not p.registered:
            ax.axvspan(k - 0.5, k + 0.5, color="tab:red", alpha=0.15, lw=0)
    ax.set_xticks(x)
    ax.set_xticklabels([p.name for p in survey.photos], rotation=90, fontsize=6)
    ax.set_xlim(-0.5, n - 0.5)
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("per photo (red band: not registered)", fontsize=10)
    fig.tight_layout()
    return _png(fig)


def pair_graph(survey: Survey) -> str | None:
    """Photos at their map position, joined by their verified pairs (colour = matches)."""
    pos = _xy(survey)
    edges = [(a, b, n) for a, b, n in survey.pairs if a in pos and b in pos]
    if not pos:
        return None
    plt = _plt()
    from matplotlib.collections import LineCollection
    fig, ax = plt.subplots(figsize=(8, 7))
    if edges:
        segs = np.array([[pos[a], pos[b]] for a, b, _ in edges])
        n = np.array([m for _, _, m in edges], dtype=float)
        lc = LineCollection(segs, array=n, cmap="viridis", linewidths=0.6 + 2.0 * n / n.max())
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, label="verified matches of the pair", shrink=0.8)
    reg = np.array([pos[p.name] for p in survey.photos if p.registered and p.name in pos])
    lost = np.array([pos[p.name] for p in survey.photos if not p.registered and p.name in pos])
    if len(reg):
        ax.scatter(reg[:, 0], reg[:, 1], c="tab:blue", s=14, zorder=3, label="registered")
    if len(lost):
        ax.scatter(lost[:, 0], lost[:, 1], c="tab:red", marker="s", s=24, zorder=3,
                   label="not registered")
    ax.autoscale()
    _labels(ax, survey)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"pair graph: {len(survey.pairs)} verified pairs", fontsize=10)
    fig.tight_layout()
    return _png(fig)
