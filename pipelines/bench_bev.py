"""DiverseBEV on a GPS-tagged survey: build pairs (real, and synthetic roll), evaluate pose mAA.

    python pipelines/bench_bev.py [--images DIR] [--output outputs/bench_bev] [--features sift,orb]
                                  [--splits real,roll] [--max-pairs N]

One reconstruction (OUTPUT/sfm, resumable) serves both builds: ``real`` (OUTPUT/bev, only the
rotations the flight produced; a lawn-mower survey fills the bins near 0 and 180 degrees) and
``roll`` (OUTPUT/bev-roll, every bin topped up with synthetically rolled pictures). Each split is
evaluated with every available method (missing weights / optional peers are listed, not fatal)
into OUTPUT/results-SPLIT. Prints, and writes to OUTPUT/table.md, the pairs per bin and a
markdown table of maa_rot / maa_trans / maa_both per method. Reruns reuse every finished stage;
features and per-pair scores live in OUTPUT/cache, shared by both splits (the real pairs of
``roll`` are those of ``real``, scored once).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# before torch is imported: busy-waiting OpenMP threads make CPU timings erratic
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from drkf_sfm.bench.bev import BuildOptions, build, evaluate  # noqa: E402
from drkf_sfm.bench.evaluate import available_methods  # noqa: E402
from drkf_sfm.bench.tables import bev_counts_table, bev_summary_table  # noqa: E402
from drkf_sfm.errors import UserError  # noqa: E402

DEFAULT_IMAGES = str(Path(__file__).resolve().parents[1].parent / "shared/datasets/caliterra/images")
SPLITS = {"real": ("bev", False), "roll": ("bev-roll", True)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--images", default=DEFAULT_IMAGES, help="survey folder (default caliterra)")
    p.add_argument("--output", default="outputs/bench_bev")
    p.add_argument("--features", default=None, help="comma-separated subset (default: all available)")
    p.add_argument("--splits", default="real,roll", help="real, roll or both (default)")
    p.add_argument("--gt-features", default="sift", help="features of the ground-truth SfM")
    p.add_argument("--pairs-per-bin", type=int, default=25)
    p.add_argument("--bin-deg", type=float, default=10.0)
    p.add_argument("--min-dist", type=float, default=20.0)
    p.add_argument("--max-dist", type=float, default=50.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-keypoints", type=int, default=4096)
    p.add_argument("--max-pairs", type=int, default=None, help="evaluate the first N pairs only")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--device", default="auto")
    args = p.parse_args(argv)

    torch.set_num_threads(args.threads)
    out = Path(args.output)
    splits = [s.strip() for s in args.splits.split(",") if s.strip()]
    if any(s not in SPLITS for s in splits):
        print(f"bench_bev: error: --splits takes {', '.join(SPLITS)}", file=sys.stderr)
        return 2
    methods = available_methods(args.features)
    lines = []
    try:
        for split in splits:
            folder, roll = SPLITS[split]
            opts = BuildOptions(gt_features=args.gt_features, min_dist=args.min_dist,
                                max_dist=args.max_dist, bin_deg=args.bin_deg,
                                pairs_per_bin=args.pairs_per_bin, seed=args.seed,
                                synthetic_roll=roll, device=args.device)
            data = build(args.images, out / folder, opts, sfm_dir=out / "sfm")
            m = data["meta"]
            results = evaluate(out / folder, methods, out / f"results-{split}",
                               max_keypoints=args.max_keypoints, device=args.device,
                               max_pairs=args.max_pairs, cache_dir=out / "cache")
            n = args.max_pairs and min(args.max_pairs, m["num_pairs"]) or m["num_pairs"]
            head = (f"## {split}: {args.images}, {m['num_registered_images']} images, "
                    f"{n} pairs evaluated ({m['num_synthetic_pairs']} synthetic in the set), "
                    f"{args.min_dist:g}-{args.max_dist:g} m, {args.max_keypoints} keypoints, "
                    f"mutual NN, seed {args.seed}")
            block = (f"{head}\n\npairs per bin:\n\n{bev_counts_table(m)}\n\n"
                     f"{bev_summary_table(results)}\n")
            print(block)
            lines.append(block)
    except UserError as e:
        print(f"bench_bev: error: {e}", file=sys.stderr)
        return 2
    (out / "table.md").write_text("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
