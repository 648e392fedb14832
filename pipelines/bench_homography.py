"""Reproduce the README homography table: MMA on the aerial benchmark (caliterra), both splits.

    python pipelines/bench_homography.py [--max-images N] [--output outputs/bench_homography]

Every available method runs with the same gray images, 4096 keypoints and mutual NN:
the project confs whose weights are shipped (drkf, rkf, base, mofa), the OpenCV/COLMAP baselines
(sift, colmap-sift, orb, akaze) and the learned peers if installed (aliked-n16, aliked-n16rot,
disk, xfeat; see docs/benchmarks.md, "Peer environment"). Missing ones are listed, not fatal.
Prints a markdown table of MMA@1/3/5/10 per split and method and writes it to ``table.md``
beside ``results.json`` and ``mma.png``. Generated views are cached, so a rerun is identical
(and faster); ``--max-images 3`` gives a quick smoke run.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# before torch is imported: busy-waiting OpenMP threads make CPU timings erratic (notes/peers.md)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from drkf_sfm.bench.evaluate import available_methods, evaluate  # noqa: E402
from drkf_sfm.bench.tables import homography_table  # noqa: E402
from drkf_sfm.errors import UserError  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", default="aerial", help="aerial[:DIR] (default caliterra) or hpatches:DIR")
    p.add_argument("--output", default="outputs/bench_homography")
    p.add_argument("--max-images", type=int, default=None, help="first N source images only (default all)")
    p.add_argument("--max-keypoints", type=int, default=4096)
    p.add_argument("--work-size", type=int, default=800)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--features", default=None, help="comma-separated subset (default: all available)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--device", default="auto")
    args = p.parse_args(argv)

    torch.set_num_threads(args.threads)
    methods = available_methods(args.features)
    try:
        results = evaluate(args.dataset, "both", methods, args.output, max_keypoints=args.max_keypoints,
                           max_images=args.max_images, seed=args.seed, work_size=args.work_size,
                           device=args.device)
    except UserError as e:
        print(f"bench_homography: error: {e}", file=sys.stderr)
        return 2
    table = homography_table(results)
    n = {s: i["n_pairs"] for s, i in results["splits"].items()}
    header = (f"{args.dataset}, {n} pairs, {args.max_keypoints} keypoints, mutual NN, "
              f"work size {args.work_size}, seed {args.seed}")
    Path(args.output, "table.md").write_text(f"{header}\n\n{table}\n")
    print(header)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
