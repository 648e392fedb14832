"""README tables from ``bev-eval`` results: mAA overall, by source and by rotation range.

    python pipelines/bev_table.py RESULTS [RESULTS ...] [--methods drkf,base,sift] [--ranges]
    python pipelines/bev_table.py --paired CACHE/METHOD_A CACHE/METHOD_B

The first form reads ``RESULTS/pairs-METHOD.json`` (per-pair records written by bev-eval) of
every folder (later folders add methods, never replace one) and prints one markdown row per
method: pairs, mAA rot / trans / both, mAA both on real and synthetic pairs, on real pairs
within 20 degrees of 0 or 180 (what a lawn-mower flight gives) and on the other real pairs,
mean match precision, matches and RANSAC inliers. ``--ranges`` prints instead mAA both by how far
each pair is turned from upright (0-30, 30-60, 60-120, 120-180 degrees either way, real and
synthetic together): where a rotation-sensitive method stops working.

``--paired`` compares two methods on the pairs both have scored (two ``bev-eval`` cache folders
of the same build, e.g. two weights of one extractor): how many pairs only one of them gets
within 5 degrees / 5 m, and the two-sided sign-test p-value of that split.
"""

from __future__ import annotations

import argparse
import json
import sys
from math import comb
from pathlib import Path

import numpy as np

from drkf_sfm.bench.pose import pose_maa

NEAR_AXIS_DEG = 20.0  # "near 0 or 180 degrees": what strips flown both ways produce
PAIRED_THRESHOLD = 5.0  # degrees and metres
RANGES_DEG = (0.0, 30.0, 60.0, 120.0, 180.0)  # edges of |rotation| from upright, either way


def _err(v) -> float:
    return float("inf") if v is None else float(v)


def _maa_both(records: list[dict]) -> float | None:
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


def ranges_row(method: str, records: list[dict]) -> str:
    """mAA both (and pair count) of ``records`` per ``RANGES_DEG`` range of ``turn_deg``."""
    turns = [turn_deg(r["rotation_deg"]) for r in records]
    cells = []
    for i, (lo, hi) in enumerate(zip(RANGES_DEG[:-1], RANGES_DEG[1:])):
        rs = [r for r, t in zip(records, turns) if (lo < t or i == 0) and t <= hi]
        v = _maa_both(rs)
        cells.append("-" if v is None else f"{v:.3f} ({len(rs)})")
    return f"| {method} | " + " | ".join(cells) + " |"


def ranges_header() -> str:
    spans = [f"{lo:g}-{hi:g} deg" for lo, hi in zip(RANGES_DEG[:-1], RANGES_DEG[1:])]
    return ("| method | " + " | ".join(f"both: {s}" for s in spans) + " |\n"
            + "|---" * (len(spans) + 1) + "|")


def row(method: str, records: list[dict]) -> str:
    """One markdown row for the per-pair ``records`` of ``method``."""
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


HEADER = ("| method | pairs | mAA rot | mAA trans | mAA both | both: real | both: synthetic | "
          f"both: real within {NEAR_AXIS_DEG:g} deg of 0/180 | both: other real | "
          "match precision | matches / inliers |\n|---|---|---|---|---|---|---|---|---|---|---|")


def table(folders: list[Path], methods: list[str] | None = None, ranges: bool = False) -> str:
    """The markdown table of every method found in ``folders`` (first folder wins); with
    ``ranges``, the table by rotation range instead."""
    found: dict[str, list[dict]] = {}
    for folder in folders:
        for path in sorted(folder.glob("pairs-*.json")):
            name = path.stem[len("pairs-"):]
            if name not in found:
                found[name] = json.loads(path.read_text())
    names = methods or sorted(found)
    missing = [n for n in names if n not in found]
    if missing:
        raise SystemExit(f"bev_table: error: no pairs-{missing[0]}.json in {', '.join(map(str, folders))}")
    if ranges:
        return "\n".join([ranges_header()] + [ranges_row(n, found[n]) for n in names])
    return "\n".join([HEADER] + [row(n, found[n]) for n in names])


def _cache_records(folder: Path) -> dict[str, dict]:
    path = folder / "pairs.jsonl"
    if not path.exists():
        raise SystemExit(f"bev_table: error: {path} does not exist")
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            out[r["key"]] = r["record"]
    return out


def paired(a: Path, b: Path) -> str:
    """Pairs only ``a`` / only ``b`` gets within 5 deg and 5 m, with the sign-test p-value."""
    ra, rb = _cache_records(a), _cache_records(b)
    common = [k for k in ra if k in rb]
    ok = lambda r: max(_err(r["err_rot"]), _err(r["err_trans"])) < PAIRED_THRESHOLD  # noqa: E731
    only_a = sum(ok(ra[k]) and not ok(rb[k]) for k in common)
    only_b = sum(ok(rb[k]) and not ok(ra[k]) for k in common)
    n = only_a + only_b
    p = min(1.0, 2 * sum(comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2 ** n) if n else 1.0
    return (f"{len(common)} common pairs; within {PAIRED_THRESHOLD:g} deg / {PAIRED_THRESHOLD:g} m: "
            f"only {a.name} {only_a}, only {b.name} {only_b}, sign test p = {p:.3f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", nargs="*", type=Path, help="bev-eval output folders")
    p.add_argument("--methods", default=None, help="comma-separated, in this order")
    p.add_argument("--ranges", action="store_true",
                   help="mAA both by rotation from upright (0-30, 30-60, 60-120, 120-180 deg)")
    p.add_argument("--paired", nargs=2, type=Path, metavar=("CACHE_A", "CACHE_B"),
                   help="compare two cache folders of bev-eval on their common pairs")
    args = p.parse_args(argv)
    if args.paired:
        print(paired(*args.paired))
        return 0
    if not args.results:
        p.error("give at least one results folder (or --paired)")
    methods = [m.strip() for m in args.methods.split(",")] if args.methods else None
    print(table(args.results, methods, args.ranges))
    return 0


if __name__ == "__main__":
    sys.exit(main())
