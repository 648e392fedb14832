"""One MMA-vs-threshold figure from several homography runs on the same views.

    python pipelines/plot_mma.py RESULTS.json [...] --output FIG.png [--methods a,b,...] [--rename old=new,...]

Runs are merged method by method (a later file wins); they must share the dataset, seed,
keypoint budget and pair counts, i.e. the same generated views, or the figure would compare
different things (``drkf_sfm.bench.plots.merge_runs``). Used for the ablation figure in docs/results.md,
whose runs were made at different times.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from drkf_sfm.bench.plots import merge_runs, plot_mma
from drkf_sfm.errors import UserError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", nargs="+", type=Path)
    p.add_argument("--output", required=True, type=Path)
    p.add_argument("--methods", help="comma-separated subset, in legend order (default: all)")
    p.add_argument("--rename", default="", help="old=new,... legend names")
    args = p.parse_args(argv)
    runs = [json.loads(r.read_text()) for r in args.results]
    rename = dict(kv.split("=", 1) for kv in args.rename.split(",") if "=" in kv)
    order = args.methods.split(",") if args.methods else None
    try:
        merged = merge_runs(runs, [str(r) for r in args.results], order, rename)
    except UserError as e:
        print(f"plot_mma: error: {e}", file=sys.stderr)
        return 2
    plot_mma(merged, args.output)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
