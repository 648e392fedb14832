"""One MMA-vs-threshold figure from several homography runs on the same views.

    python pipelines/plot_mma.py RESULTS.json [...] --output FIG.png [--methods a,b,...] [--rename old=new,...]

Runs are merged method by method (a later file wins); they must share the dataset, seed,
keypoint budget and pair counts, i.e. the same generated views, or the figure would compare
different things. Used for the README's ablation figure, whose runs were made at different times.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from drkf_sfm.bench.plots import plot_mma

SAME = ("dataset", "settings.max_keypoints", "settings.seed", "settings.max_images")


def _get(d: dict, dotted: str):
    for k in dotted.split("."):
        d = d.get(k, {}) if isinstance(d, dict) else {}
    return d


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", nargs="+", type=Path)
    p.add_argument("--output", required=True, type=Path)
    p.add_argument("--methods", help="comma-separated subset, in legend order (default: all)")
    p.add_argument("--rename", default="", help="old=new,... legend names")
    args = p.parse_args(argv)
    runs = [json.loads(r.read_text()) for r in args.results]
    merged = json.loads(json.dumps(runs[0]))
    for path, run in zip(args.results[1:], runs[1:]):
        for key in SAME:
            if _get(run, key) != _get(merged, key):
                print(f"plot_mma: error: {path} differs in {key}", file=sys.stderr)
                return 2
        for split, info in run["splits"].items():
            if split not in merged["splits"] or info["n_pairs"] != merged["splits"][split]["n_pairs"]:
                print(f"plot_mma: error: {path} has other pairs in split {split}", file=sys.stderr)
                return 2
            merged["splits"][split]["methods"].update(info["methods"])
    rename = dict(kv.split("=", 1) for kv in args.rename.split(",") if "=" in kv)
    order = args.methods.split(",") if args.methods else None
    for info in merged["splits"].values():
        methods = info["methods"]
        keep = order or list(methods)
        missing = [m for m in keep if m not in methods]
        if missing:
            print(f"plot_mma: error: no results for {', '.join(missing)}", file=sys.stderr)
            return 2
        info["methods"] = {rename.get(m, m): methods[m] for m in keep}
    plot_mma(merged, args.output)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
