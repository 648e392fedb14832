"""Sub-command ``eval-homography``: the HPatches / aerial MMA benchmark."""

from __future__ import annotations

import argparse

from .metrics import THRESHOLDS


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``eval-homography`` to the ``drkf-sfm`` command."""
    p = subparsers.add_parser(
        "eval-homography",
        help="MMA benchmark on HPatches or generated aerial views (standard and rotated)",
        description="Match reference image 1 against targets 2..6 with mutual NN and report the mean "
                    "matching accuracy at 1..10 px (D2-Net protocol). Writes results.json and mma.png.")
    p.add_argument("--dataset", default="aerial",
                   help="aerial[:DIR] (views generated from the photos in DIR; default the caliterra "
                        "images) or hpatches:DIR (hpatches-sequences-release)")
    p.add_argument("--split", default="both", help="standard, rotated or both (default)")
    p.add_argument("--features", default="sift", help="comma-separated extractor names, e.g. drkf,sift,orb")
    p.add_argument("--output", required=True, help="results folder (results.json, mma.png, per-pair files)")
    p.add_argument("--max-keypoints", type=int, default=4096, help="keypoint budget of every method")
    p.add_argument("--max-images", type=int, default=None,
                   help="use only the first N aerial source images / HPatches sequences")
    p.add_argument("--seed", type=int, default=0, help="seed of the generated views and rotation angles")
    p.add_argument("--work-size", type=int, default=800,
                   help="long side (px) the aerial sources are resized to (HPatches stays native)")
    p.add_argument("--cache-dir", default=None, help="generated aerial views (default OUTPUT/cache)")
    p.add_argument("--device", default="auto", help="device for the learned extractors")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .evaluate import evaluate
    from .tables import homography_table

    results = evaluate(args.dataset, args.split, args.features, args.output,
                       max_keypoints=args.max_keypoints, max_images=args.max_images, seed=args.seed,
                       work_size=args.work_size, cache_dir=args.cache_dir, device=args.device,
                       thresholds=THRESHOLDS, progress=not args.no_progress)
    print(homography_table(results))
    print(f"wrote {args.output}/results.json and {args.output}/mma.png")
    return 0
