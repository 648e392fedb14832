"""The docs/results.md tables from ``bev-eval`` results: mAA overall, by source and by rotation range.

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

The tables are ``drkf_sfm.bench.tables.bev_source_table``, ``bev_ranges_table`` and
``paired_comparison``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drkf_sfm.bench.bev import cached_records, method_records
from drkf_sfm.bench.tables import bev_ranges_table, bev_source_table, paired_comparison
from drkf_sfm.errors import UserError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", nargs="*", type=Path, help="bev-eval output folders")
    p.add_argument("--methods", default=None, help="comma-separated, in this order")
    p.add_argument("--ranges", action="store_true",
                   help="mAA both by rotation from upright (0-30, 30-60, 60-120, 120-180 deg)")
    p.add_argument("--paired", nargs=2, type=Path, metavar=("CACHE_A", "CACHE_B"),
                   help="compare two cache folders of bev-eval on their common pairs")
    args = p.parse_args(argv)
    try:
        if args.paired:
            a, b = args.paired
            print(paired_comparison(cached_records(a), cached_records(b), a.name, b.name))
            return 0
        if not args.results:
            p.error("give at least one results folder (or --paired)")
        methods = [m.strip() for m in args.methods.split(",")] if args.methods else None
        records = method_records(args.results, methods)
    except UserError as e:
        raise SystemExit(f"bev_table: error: {e}") from None
    print((bev_ranges_table if args.ranges else bev_source_table)(records))
    return 0


if __name__ == "__main__":
    sys.exit(main())
