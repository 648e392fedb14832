"""The markdown tables of the benchmarks, as the README and ``docs/results.md`` show them.

Pure functions of results already computed (``results.json``, per-pair records,
``summary.json``): the CLI commands and the scripts in ``pipelines/`` only read files and print
what these return. Homography: ``homography_table`` (``eval-homography``) and
``upsample_table``. BEV: ``bev_summary_table`` (``bev-eval``), ``bev_counts_table``
(``bev-build``), ``bev_source_table`` (mAA by source and near/far from the flight axis),
``bev_ranges_table`` (mAA by rotation from upright) and ``paired_comparison`` (sign test of two
methods on common pairs). SfM: ``sfm_summary_markdown`` (``pipelines/bench_sfm.py``) and the
camera-model study's ``camera_model_header`` / ``camera_model_row``.
"""

from __future__ import annotations

import json
from math import comb
from typing import Any, Mapping, Sequence

import numpy as np

from .pose import pose_maa

Records = Sequence[Mapping[str, Any]]

NEAR_AXIS_DEG = 20.0  # "near 0 or 180 degrees": what strips flown both ways produce
PAIRED_THRESHOLD = 5.0  # degrees and metres
RANGES_DEG = (0.0, 30.0, 60.0, 120.0, 180.0)  # edges of |rotation| from upright, either way
# Stage order of the SfM benchmark's timings (ours, then the peer's).
SFM_STAGES = ("extract", "pairs", "match", "import", "map", "georef", "report")


# ----------------------------------------------------------------------------- homography

def homography_table(results: Mapping[str, Any], at: Sequence[int] = (1, 3, 5, 10)) -> str:
    """A markdown table of MMA@``at`` per split and method, with mean keypoints and matches."""
    splits = list(results["splits"])
    methods = list(dict.fromkeys(m for s in splits for m in results["splits"][s]["methods"]))
    head = ["method"]
    for s in splits:
        head += [f"{s} MMA@{'/'.join(map(str, at))}", f"{s} #kp", f"{s} #matches"]
    head.append("s/img")
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in methods:
        cells, times = [m], []
        for s in splits:
            e = results["splits"][s]["methods"].get(m)
            if e is None:
                cells += ["n/a"] * 3
                continue
            cells += ["/".join(f"{e['mma'][str(t)]:.2f}" for t in at), f"{e['mean_keypoints']:.0f}",
                      f"{e['mean_matches']:.0f}"]
            if e.get("time_per_image_s") is not None:
                times.append(e["time_per_image_s"])
        cells.append(f"{np.mean(times):.2f}" if times else "n/a")
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def upsample_table(results: Mapping[str, Any]) -> str:
    """One row per split and method: MMA at 1/3/5/10 px, matches, seconds per view."""
    rows = ["| split | method | MMA@1/3/5/10 | matches | s/view |\n|---|---|---|---|---|"]
    for split, v in results["splits"].items():
        for name, r in v["methods"].items():
            mma = "/".join(f"{r['mma'][str(t)]:.2f}" for t in (1, 3, 5, 10))
            rows.append(f"| {split} | {name} | {mma} | {r['mean_matches']:.0f} | "
                        f"{r['time_per_image_s']:.2f} |")
    return "\n".join(rows)


# ----------------------------------------------------------------------------- BEV

def bev_summary_table(results: Mapping[str, Mapping[str, Any]]) -> str:
    """| method | maa_rot | maa_trans | maa_both | pairs | failed | matches | inliers |"""
    rows = ["| method | mAA rot | mAA trans | mAA both | pairs | failed | matches | inliers |",
            "|---|---|---|---|---|---|---|---|"]
    for m, e in results.items():
        rows.append(f"| {m} | {e['maa_rot']:.3f} | {e['maa_trans']:.3f} | {e['maa_both']:.3f} | "
                    f"{e['n_pairs']} | {e['failed']} | {e['mean_matches']:.0f} | "
                    f"{e['mean_inliers']:.0f} |")
    return "\n".join(rows)


def bev_counts_table(meta: Mapping[str, Any]) -> str:
    """One markdown row of pairs per bin (real + synthetic)."""
    real, syn = meta["real_counts_per_bin"], meta["synthetic_counts_per_bin"]
    head = "| bin [deg] | " + " | ".join(real) + " |"
    sep = "|---|" + "---|" * len(real)
    r1 = "| real | " + " | ".join(str(real[k]) for k in real) + " |"
    r2 = "| synthetic | " + " | ".join(str(syn[k]) for k in real) + " |"
    return "\n".join([head, sep, r1, r2])


def _err(v: float | None) -> float:
    return float("inf") if v is None else float(v)


def _maa_both(records: Records) -> float | None:
    if not records:
        return None
    return pose_maa([_err(r["err_rot"]) for r in records],
                    [_err(r["err_trans"]) for r in records])["maa_both"]


def near_axis(rotation_deg: float) -> bool:
    """Within ``NEAR_AXIS_DEG`` of 0 or 180 degrees."""
    d = rotation_deg % 180.0
    return min(d, 180.0 - d) <= NEAR_AXIS_DEG


def turn_deg(rotation_deg: float) -> float:
    """How far a pair is turned from upright, either way: in [0, 180]."""
    d = rotation_deg % 360.0
    return min(d, 360.0 - d)


BEV_SOURCE_HEADER = (
    "| method | pairs | mAA rot | mAA trans | mAA both | both: real | both: synthetic | "
    f"both: real within {NEAR_AXIS_DEG:g} deg of 0/180 | both: other real | "
    "match precision | matches / inliers |\n|---|---|---|---|---|---|---|---|---|---|---|")


def bev_source_row(method: str, records: Records) -> str:
    """One row of ``bev_source_table`` for the per-pair ``records`` of ``method``."""
    m = pose_maa([_err(r["err_rot"]) for r in records], [_err(r["err_trans"]) for r in records])
    real = [r for r in records if not r["synthetic"]]
    parts = {
        "real": _maa_both(real),
        "synthetic": _maa_both([r for r in records if r["synthetic"]]),
        "near": _maa_both([r for r in real if near_axis(r["rotation_deg"])]),
        "other": _maa_both([r for r in real if not near_axis(r["rotation_deg"])]),
    }
    prec = [r["match_precision"] for r in records if r.get("match_precision") is not None]
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    return (f"| {method} | {len(records)} | {m['maa_rot']:.3f} | {m['maa_trans']:.3f} | "
            f"{m['maa_both']:.3f} | {fmt(parts['real'])} | {fmt(parts['synthetic'])} | "
            f"{fmt(parts['near'])} | {fmt(parts['other'])} | "
            f"{fmt(float(np.mean(prec)) if prec else None)} | "
            f"{np.mean([r['n_matches'] for r in records]):.0f} / "
            f"{np.mean([r['n_inliers'] for r in records]):.0f} |")


def bev_source_table(records: Mapping[str, Records]) -> str:
    """Per method (in the mapping's order): pairs, mAA rot / trans / both, mAA both on real and
    synthetic pairs, on real pairs within ``NEAR_AXIS_DEG`` of 0 or 180 (what a lawn-mower
    flight gives) and on the other real pairs, match precision, matches and RANSAC inliers."""
    return "\n".join([BEV_SOURCE_HEADER] + [bev_source_row(m, r) for m, r in records.items()])


def bev_ranges_header() -> str:
    spans = [f"{lo:g}-{hi:g} deg" for lo, hi in zip(RANGES_DEG[:-1], RANGES_DEG[1:])]
    return ("| method | " + " | ".join(f"both: {s}" for s in spans) + " |\n"
            + "|---" * (len(spans) + 1) + "|")


def bev_ranges_row(method: str, records: Records) -> str:
    """mAA both (and pair count) of ``records`` per ``RANGES_DEG`` range of ``turn_deg``."""
    turns = [turn_deg(r["rotation_deg"]) for r in records]
    cells = []
    for i, (lo, hi) in enumerate(zip(RANGES_DEG[:-1], RANGES_DEG[1:])):
        rs = [r for r, t in zip(records, turns) if (lo < t or i == 0) and t <= hi]
        v = _maa_both(rs)
        cells.append("-" if v is None else f"{v:.3f} ({len(rs)})")
    return f"| {method} | " + " | ".join(cells) + " |"


def bev_ranges_table(records: Mapping[str, Records]) -> str:
    """mAA both by how far each pair is turned from upright (``RANGES_DEG``, either way, real
    and synthetic together): where a rotation-sensitive method stops working."""
    return "\n".join([bev_ranges_header()] + [bev_ranges_row(m, r) for m, r in records.items()])


def sign_test_p(only_a: int, only_b: int) -> float:
    """Two-sided exact sign-test p-value of a split of discordant pairs (1.0 for none)."""
    n = only_a + only_b
    if not n:
        return 1.0
    return min(1.0, 2 * sum(comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2 ** n)


def paired_comparison(a: Mapping[str, Mapping[str, Any]], b: Mapping[str, Mapping[str, Any]],
                      name_a: str, name_b: str) -> str:
    """Of the pairs both record sets hold (same keys): how many only ``a`` / only ``b`` gets
    within ``PAIRED_THRESHOLD`` degrees and metres, with the sign-test p-value of that split."""
    common = [k for k in a if k in b]
    ok = lambda r: max(_err(r["err_rot"]), _err(r["err_trans"])) < PAIRED_THRESHOLD  # noqa: E731
    only_a = sum(ok(a[k]) and not ok(b[k]) for k in common)
    only_b = sum(ok(b[k]) and not ok(a[k]) for k in common)
    p = sign_test_p(only_a, only_b)
    return (f"{len(common)} common pairs; within {PAIRED_THRESHOLD:g} deg / {PAIRED_THRESHOLD:g} m: "
            f"only {name_a} {only_a}, only {name_b} {only_b}, sign test p = {p:.3f}")


# ----------------------------------------------------------------------------- SfM

def _f(v: Any, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def _stages(t: Mapping[str, Any]) -> str:
    parts = []
    for s in SFM_STAGES:
        if s in t:
            v = t[s]
            if v is not None:
                parts.append(f"{s} {v:.0f}" if isinstance(v, (int, float)) else f"{s} ({v})")
    return ", ".join(parts) or "-"


def sfm_summary_markdown(summary: Mapping[str, Any]) -> str:
    """summary.md of the SfM benchmark: the main table, the GPS residual pattern and the model
    agreement, then notes (failures, unregistered images) and the command."""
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


def camera_model_header(against: bool = False) -> str:
    """Header of the camera-model study's table (``pipelines/camera_model_ba.py``); ``against``
    adds the camera-centre agreement column."""
    extra = " centres vs --against: median / max (m), scale |" if against else ""
    return ("| camera model | mean reprojection error before / after BA (px) | parameters |"
            + extra + "\n|---|---|---|" + ("---|" if against else ""))


def camera_model_row(model: str, before: float, after: float, params: Sequence[float],
                     against: bool = False, agreement: Mapping[str, Any] | None = None) -> str:
    """One row of the camera-model study: reprojection error before / after BA, the camera's
    parameters and, with ``against``, the centre ``agreement`` (None: not computable)."""
    line = f"| {model} | {before:.3f} / {after:.3f} | {', '.join(f'{v:.5g}' for v in params)} |"
    if against:
        line += (" - |" if agreement is None else
                 f" {agreement['median_m']:.2f} / {agreement['max_m']:.2f}, "
                 f"{agreement['scale']:.4f} |")
    return line
