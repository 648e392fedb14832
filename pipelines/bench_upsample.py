"""How much does enlarging the input help a network's keypoints? The aerial homography benchmark
for one model at several upsampling factors (the networks' ``upsample`` setting, passed through
their conf; its default is ``ModelExtractor.default_conf``).

    python pipelines/bench_upsample.py [--features drkf] [--factors 1 1.5 2] [--max-images 4]

Prints one row per split and factor (MMA at 1/3/5/10 px, matches, seconds per view) and writes
``OUTPUT/results.json``.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from drkf_sfm.bench.evaluate import evaluate  # noqa: E402
from drkf_sfm.bench.tables import upsample_table  # noqa: E402
from drkf_sfm.errors import UserError  # noqa: E402
from drkf_sfm.features.extractors import get_extractor  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--features", default="drkf", help="a project conf or a .pt weights file")
    p.add_argument("--factors", type=float, nargs="+", default=[1.0, 1.5, 2.0])
    p.add_argument("--max-images", type=int, default=4)
    p.add_argument("--dataset", default="aerial")
    p.add_argument("--cache-dir", default="outputs/hom25/cache")
    p.add_argument("--output", default="outputs/bench_upsample")
    p.add_argument("--device", default="cpu")
    args = p.parse_args()

    methods = []
    for f in args.factors:
        try:  # upsample is a setting of the project's networks only
            ex = get_extractor({"name": args.features, "upsample": f}, device=args.device)
        except UserError as e:
            raise SystemExit(f"bench_upsample: error: {e}") from None
        methods.append((f"{args.features} x{f:g}", ex))
    res = evaluate(args.dataset, "both", methods, output=args.output, max_images=args.max_images,
                   cache_dir=args.cache_dir, device=args.device, plot=False)
    print(upsample_table(res))


if __name__ == "__main__":
    main()
