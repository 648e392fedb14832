"""``report.html``: the survey quality report, one self-contained file that opens offline.

Everything is inline: CSS, the figures as PNG ``data:`` URIs, the 3D viewer's JavaScript
(``viewer.js``, hand-written, no library) and its data as JSON. The page holds no reference to
the network, so it opens the same on a laptop in the field. Its numbers come from report.json
(the machine-readable source) and the model, database and EXIF behind it.
"""

from __future__ import annotations

import datetime
import html
import json
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__, atomic
from . import figures
from .survey import Survey, height_mask, in_box, point_arrays, survey_box

NAME = "report.html"
MAX_VIEWER_POINTS = 40000
STAGES = ("extract", "pairs", "match", "import", "map", "georef", "report")

CSS = """
body{font-family:system-ui,sans-serif;margin:0 auto;max-width:1100px;padding:0 16px 40px;color:#222}
h1{font-size:1.5em;margin-bottom:0} h2{margin-top:1.8em;border-bottom:1px solid #ccc}
.sub{color:#666;margin-top:4px} table{border-collapse:collapse;font-size:14px}
td,th{padding:3px 10px;border-bottom:1px solid #eee;text-align:left} td.n{text-align:right}
.cards{display:flex;flex-wrap:wrap;gap:10px;margin:12px 0}
.card{background:#f4f6f8;border-radius:6px;padding:8px 14px;min-width:120px}
.card b{display:block;font-size:1.5em} .bad{color:#c0392b} .ok{color:#1e7d32} .warn{color:#b26a00}
.verdict{font-size:1.3em;padding:8px 12px;border-radius:6px;background:#f4f6f8}
img{max-width:100%} #viewer{width:100%;height:520px;border:1px solid #ccc;cursor:grab;touch-action:none}
.scroll{max-height:420px;overflow:auto}
"""


def _e(v: Any) -> str:
    return html.escape(str(v))


def _f(v: Any, fmt: str, unit: str = "") -> str:
    if v is None:
        return "n/a"
    return f"{format(v, fmt)}{unit}"


def summary(survey: Survey) -> list[tuple[str, str, str]]:
    """(key, label, formatted value) of the headline numbers, all from report.json."""
    r = survey.report
    res = r.get("gps_residuals") or {}
    h, v = res.get("horizontal_m", {}), res.get("vertical_m", {})
    rows = [("images", "photos", _f(r.get("images"), "d")),
            ("registered", "registered", _f(r.get("registered"), "d")),
            ("points3D", "3D points", _f(r.get("points3D"), "d")),
            ("observations", "observations", _f(r.get("observations"), "d")),
            ("mean_reprojection_error_px", "mean reprojection error",
             _f(r.get("mean_reprojection_error_px"), ".3f", " px")),
            ("mean_track_length", "mean track length", _f(r.get("mean_track_length"), ".2f"))]
    for key, label, d in (("horizontal", "horizontal", h), ("vertical", "vertical", v)):
        for stat in ("median", "mean", "max"):
            rows.append((f"gps_{key}_{stat}", f"GPS residual {label} {stat}",
                         _f(d.get(stat), ".2f", " m")))
    return rows


def _cards(survey: Survey) -> str:
    out = []
    for key, label, value in summary(survey):
        cls = ""
        if key == "registered":
            cls = ' class="ok"' if survey.report.get("registered") == survey.report.get(
                "images") else ' class="bad"'
        out.append(f'<div class="card">{_e(label)}<b data-key="{key}"{cls}>{_e(value)}</b></div>')
    return '<div class="cards">' + "".join(out) + "</div>"


def _verdict(survey: Survey) -> str:
    """The verdict first, then every check with its thresholds (report.json ``verdict``)."""
    v = survey.report.get("verdict")
    if not v:
        return ""
    cls = {"good": "ok", "suspect": "warn", "failed": "bad"}.get(v["verdict"], "bad")
    head = (f'<p class="verdict {cls}" data-verdict="{_e(v["verdict"])}"><b>Verdict: '
            f'{_e(v["verdict"].upper())}</b> &mdash; {_e(v["registered_consistent"])} of '
            f'{_e(survey.report.get("images"))} photos placed consistently with their GPS</p>')
    reasons = "".join(f'<p class="{cls}">{_e(r)}</p>' for r in v.get("reasons") or [])
    rows = [[c["what"], c["value"], c["suspect_if"], c["failed_if"], c["status"]] for c in v.get("checks") or []]
    off = [[n, why] for n, why in (v.get("inconsistent") or {}).items()]
    return (head + reasons + _table(["check", "value", "suspect if", "failed if", "status"], rows, {1})
            + (_table(["photo not counted as placed", "why"], off) if off else ""))


def _orthophoto(survey: Survey) -> list[str]:
    """The orthophoto with the cameras over it, and what it was made of (export.json)."""
    b64 = figures.orthophoto_view(survey)
    if b64 is None:
        return []
    try:
        info = json.loads((survey.output_dir / "export.json").read_text()).get("orthophoto") or {}
    except (OSError, ValueError):
        info = {}
    line = (f'<p class="sub">{_e(info.get("width"))} x {_e(info.get("height"))} px at '
            f'{_e(info.get("gsd_m"))} m from {_e(info.get("photos_used"))} photos; surface model '
            f'cells of {_e(info.get("dsm_cell_m"))} m, smoothed at {_e(info.get("dsm_smoothing_m"))} m '
            f'(orthophoto.tif, dsm.tif)</p>') if info else ""
    return ["<h2>Orthophoto</h2>", line, _fig(b64, "orthophoto")]


def _warnings(survey: Survey) -> str:
    return "".join(f'<p class="bad">Warning: {_e(w)}</p>'
                   for w in survey.report.get("warnings") or [])


def _table(head: list[str], rows: list[list[Any]], numeric: set[int] = frozenset()) -> str:
    th = "".join(f"<th>{_e(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(
        f'<td class="n">{_e(c)}</td>' if k in numeric else f"<td>{_e(c)}</td>"
        for k, c in enumerate(row)) + "</tr>" for row in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def _timings(survey: Survey) -> str:
    t = survey.report.get("timings_s") or {}
    resumed = set(survey.report.get("resumed_stages") or [])
    names = [s for s in STAGES if s in t] + [s for s in t if s not in STAGES]
    rows = [[s, _f(t[s], ".1f", " s"), "earlier run (resumed)" if s in resumed else "this run"]
            for s in names]
    total = sum(v for v in t.values() if isinstance(v, (int, float)))
    rows.append(["total", f"{total:.1f} s", ""])
    return _table(["stage", "time", "done by"], rows, numeric={1})


def _georef(survey: Survey) -> str:
    g = survey.report.get("georegistration") or {}
    if not g.get("registered"):
        return (f'<p class="bad">Not geo-registered: {_e(g.get("reason") or "no GPS")}. The '
                "model is in an arbitrary frame and scale; no LAS or map positions.</p>")
    o = g.get("origin", {})
    rows = [["frame of the model", g.get("crs", "")],
            ["ENU origin (WGS84)", f"{o.get('lat', 0):.7f}, {o.get('lon', 0):.7f}, "
                                   f"{o.get('alt', 0):.2f} m"],
            ["map CRS of the exports", f"{survey.frame.crs_name} ({survey.frame.crs.name})"],
            ["GPS inliers", f"{g.get('num_inliers')} of {g.get('num_images_with_gps')}"],
            ["vertical", g.get("vertical", "")],
            ["mean view tilt from nadir", _f(g.get("mean_view_tilt_from_nadir_deg"), ".1f", " deg")],
            ["left out, placed far from their GPS", ", ".join(survey.report.get("dropped_far_from_gps") or [])
             or "none"]]
    return _table(["", ""], rows)


def _fig(b64: str | None, alt: str) -> str:
    if b64 is None:
        return "<p>(nothing to show)</p>"
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{b64}">'


def viewer_data(survey: Survey) -> dict[str, Any]:
    """Points (subsampled), camera centres, view directions and GPS for the 3D viewer."""
    pts: dict[str, Any] = {"points": [], "colors": [], "cameras": [], "gps": []}
    pts["units"] = "m" if survey.frame is not None else "model units"
    if survey.rec is not None and survey.rec.num_points3D():
        a = point_arrays(survey.rec)
        cams = np.array([p.centre_enu for p in survey.photos if p.centre_enu is not None])
        keep = in_box(a["xyz"], survey_box(survey)) & height_mask(a["xyz"], cams.reshape(-1, 3))
        idx = np.flatnonzero(keep)
        if len(idx) > MAX_VIEWER_POINTS:
            idx = np.sort(np.random.default_rng(0).choice(idx, MAX_VIEWER_POINTS, replace=False))
        pts["points"] = np.round(a["xyz"][idx], 2).ravel().tolist()
        rgb = a["rgb"][idx].astype(np.int64)
        pts["colors"] = ((rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]).tolist()
    pts["gps"] = [[*np.round(p.gps_enu, 2).tolist(), int(p.registered)]
                  for p in survey.photos if p.gps_enu is not None]
    for p in survey.photos:
        if p.centre_enu is None:
            continue
        view = survey.rec.find_image_with_name(p.name).viewing_direction()
        g = np.round(p.gps_enu, 2).tolist() if p.gps_enu is not None else [None] * 3
        pts["cameras"].append([*np.round(p.centre_enu, 2).tolist(), *g,
                               *np.round(view, 3).tolist()])
    return pts


def _viewer(survey: Survey) -> str:
    vd = viewer_data(survey)
    # "</" inside a <script> would end it early; "<\/" is the same JSON string
    data = json.dumps(vd, separators=(",", ":")).replace("</", "<\\/")
    js = resources.files(__package__).joinpath("viewer.js").read_text(encoding="utf-8")
    return (f'<p>{len(vd["points"]) // 3} points shown. Drag to orbit, shift-drag to '
            'pan, wheel to zoom, double-click to reset. Blue: cameras, '
            'red crosses: EXIF GPS (black: photo not registered), red lines: residuals.</p>'
            '<p><button id="viewer-top">top</button> <button id="viewer-oblique">oblique'
            '</button> <button id="viewer-side">side</button> <label><input type="checkbox" '
            'id="viewer-gps" checked> GPS and residuals</label> <label>point size <select '
            'id="viewer-size"><option>1</option><option selected>2</option><option>3</option>'
            '</select></label></p><canvas id="viewer"></canvas>'
            f'<script type="application/json" id="viewer-data">{data}</script>'
            f"<script>{js}</script>")


def _photos(survey: Survey) -> str:
    rows = []
    for p in survey.photos:
        state = "yes" if p.registered else "no"
        rows.append([p.name, state, p.keypoints if p.keypoints is not None else "n/a",
                     p.verified_pairs, p.verified_matches, p.observations,
                     _f(p.residual_h, ".2f"), _f(p.residual_v, ".2f"),
                     "yes" if p.gps is not None else "no"])
    return '<div class="scroll">' + _table(
        ["photo", "registered", "keypoints", "verified pairs", "verified matches",
         "observations", "GPS residual h (m)", "v (m)", "GPS"], rows,
        numeric={2, 3, 4, 5, 6, 7}) + "</div>"


def _failed(survey: Survey) -> str:
    lost = [p for p in survey.photos if not p.registered]
    if not lost:
        return '<p class="ok">Every photo was registered.</p>'
    rows = [[p.name, p.why] for p in lost]
    return '<div id="failed">' + _table(["photo", "why"], rows) + "</div>"


def _outputs(survey: Survey, files: list[str]) -> str:
    # relative links only: they open the files beside report.html, offline
    items = "".join(f'<li><a href="{_e(f)}">{_e(f)}</a></li>' for f in files)
    return f"<ul>{items}</ul><p>Formats, frames and fields: docs/outputs.md.</p>"


def build(survey: Survey, files: list[str] = ()) -> str:
    """The whole page."""
    r = survey.report
    now = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    settings = r.get("settings") or {}
    parts = [
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">",
        f"<title>drkf-sfm report: {_e(survey.output_dir.name)}</title>",
        f"<style>{CSS}</style></head><body>",
        f"<h1>Survey report: {_e(survey.output_dir.name)}</h1>",
        f'<p class="sub">drkf-sfm {_e(__version__)}, written {_e(now)}'
        + (f", features {_e(settings.get('features'))}" if settings else "") + "</p>",
        _verdict(survey),
        "<h2>Summary</h2>", _cards(survey), _warnings(survey),
        "<h2>Geo-registration</h2>", _georef(survey),
        "<h2>Time per stage</h2>", _timings(survey),
        "<h2>Top view: cameras against GPS</h2>", _fig(figures.top_view(survey), "top view"),
        *_orthophoto(survey),
        "<h2>3D view</h2>", _viewer(survey),
        "<h2>Reprojection error and track length</h2>",
        _fig(figures.histograms(survey), "histograms"),
        "<h2>Keypoints and verified matches per photo</h2>",
        _fig(figures.per_photo(survey), "per photo"), _photos(survey),
        "<h2>Pair graph</h2>", _fig(figures.pair_graph(survey), "pair graph"),
        "<h2>Photos that failed, and why</h2>", _failed(survey),
    ]
    if settings:
        parts += ["<h2>Settings</h2>", _table(["setting", "value"],
                                              [[k, v] for k, v in settings.items()])]
    if files:
        parts += ["<h2>Output files</h2>", _outputs(survey, list(files))]
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write(survey: Survey, files: list[str] = ()) -> Path:
    """Write ``report.html``; ``files`` (names in the output folder) are listed with links."""
    path = survey.output_dir / NAME
    atomic.write_text(path, build(survey, files))
    return path
