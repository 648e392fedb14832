"""Keypoint localisation: drkf-v3's sub-pixel refinements on the aerial homography benchmark.

    python pipelines/bench_subpixel.py --output outputs/hom25_subpixel --cache-dir outputs/hom25/cache

The same shipped network and matcher (steered subset, ratio 0.85, reconstruct's default), with
its keypoints refined by a soft-argmax of the 3x3 scores (the default, what the localisation
term trains), by a separable parabola fit (SIFT's) or not at all: MMA at 1-10 px, so what
localisation alone changes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drkf_sfm.bench.evaluate import evaluate
from drkf_sfm.features.extractors import get_extractor
from drkf_sfm.matching.confs import for_features

REFINEMENTS = ("softmax", "quadratic", False)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--output", type=Path, default=Path("outputs/hom25_subpixel"))
    p.add_argument("--cache-dir", type=Path, default=None)
    p.add_argument("--max-images", type=int, default=25)
    p.add_argument("--features", default="drkf-v3")
    args = p.parse_args(argv)
    matcher = f"{for_features(args.features)}@steerer={args.features}"
    methods = [(f"{args.features}-subpixel-{r or 'none'}+{matcher}",
                get_extractor({"name": args.features, "subpixel": r}, max_keypoints=4096))
               for r in REFINEMENTS]
    results = evaluate("aerial", "both", methods, output=args.output, max_images=args.max_images,
                       cache_dir=args.cache_dir)
    for split, info in results["splits"].items():
        for name, row in info["methods"].items():
            mma = " / ".join(f"{row['mma'][t]:.3f}" for t in ("1", "2", "3", "5"))
            print(f"{split:9s} {name}: MMA@1/2/3/5 {mma}, correct@3 {row['mean_correct_3px']:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
