"""Sub-commands ``bev-build`` and ``bev-eval``: the DiverseBEV relative-pose benchmark."""

from __future__ import annotations

import argparse

from ..sfm.database import CAMERA_MODELS, DEFAULT_CAMERA_MODEL


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``bev-build`` and ``bev-eval`` to the ``drkf-sfm`` command."""
    from .bev import DEFAULT_MIN_COVISIBLE

    p = subparsers.add_parser(
        "bev-build",
        help="DiverseBEV ground truth and rotation-binned pairs from a GPS-tagged survey",
        description="Reconstruct the survey with GPS priors (OUTPUT/sfm, resumable), undistort it, "
                    "export K, R, t, centre and sparse depth per image and sample pairs "
                    "MIN-DIST..MAX-DIST metres apart, up to PAIRS-PER-BIN per rotation bin. "
                    "Writes OUTPUT/bev.json and OUTPUT/pairs_per_bin.png.")
    p.add_argument("images", help="folder of GPS-tagged photos")
    p.add_argument("--output", required=True, help="BEV folder")
    p.add_argument("--gt-features", default="sift",
                   help="features of the ground-truth reconstruction (sift, drkf, ...; default sift)")
    p.add_argument("--min-dist", type=float, default=20.0, help="minimum camera distance (m)")
    p.add_argument("--max-dist", type=float, default=50.0, help="maximum camera distance (m)")
    p.add_argument("--bin-deg", type=float, default=10.0, help="rotation bin width (degrees)")
    p.add_argument("--pairs-per-bin", type=int, default=25, help="pairs kept per bin")
    p.add_argument("--seed", type=int, default=0, help="seed of the pair draw")
    p.add_argument("--min-covisible", type=int, default=DEFAULT_MIN_COVISIBLE,
                   help="3D points a pair must share to be a candidate")
    p.add_argument("--synthetic-roll", action="store_true",
                   help="top up every bin with pairs whose second picture is rolled in-plane "
                        "(exact rotated camera; marked synthetic)")
    p.add_argument("--sfm-dir", default=None,
                   help="reconstruction folder to make or reuse (default OUTPUT/sfm)")
    p.add_argument("--max-keypoints", type=int, default=4096, help="keypoints of the reconstruction")
    p.add_argument("--resize-max", type=int, default=1600,
                   help="long side (px) for the reconstruction's features")
    p.add_argument("--camera-model", choices=CAMERA_MODELS, default=DEFAULT_CAMERA_MODEL,
                   help="camera model of the reconstruction (default %(default)s)")
    p.add_argument("--device", default="auto", help="device for learned features")
    p.add_argument("--overwrite", action="store_true",
                   help="redo the reconstruction in --sfm-dir from scratch (e.g. after an upgrade)")
    p.set_defaults(func=_build)

    p = subparsers.add_parser(
        "bev-eval",
        help="relative-pose mAA of feature methods on a DiverseBEV folder",
        description="For every pair: extract (cached), mutual-NN match, essential-matrix RANSAC "
                    "with the ground-truth K; rotation (deg) and translation (m) errors; mAA "
                    "over 1..10 deg / 1..10 m overall and per rotation bin. Writes "
                    "OUTPUT/results.json, curves.png and match pictures.")
    p.add_argument("bev", help="BEV folder (or its bev.json)")
    p.add_argument("--features", default="sift", help="comma-separated extractor names, e.g. drkf,sift")
    p.add_argument("--output", required=True, help="results folder")
    p.add_argument("--max-keypoints", type=int, default=4096, help="keypoint budget of every method")
    p.add_argument("--max-pairs", type=int, default=None, help="only the first N pairs (quick runs)")
    p.add_argument("--pictures", type=int, default=4, help="match pictures per method")
    p.add_argument("--cache-dir", default=None,
                   help="features and per-pair results (default OUTPUT/cache); share one "
                        "between builds of the same survey to score each pair once")
    p.add_argument("--device", default="auto", help="device for learned extractors")
    p.add_argument("--workers", type=int, default=None,
                   help="pairs scored at once (default: one per core; same results for any)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_eval)


def _build(args: argparse.Namespace) -> int:
    from .bev import BuildOptions, build
    from .tables import bev_counts_table

    opts = BuildOptions(gt_features=args.gt_features, min_dist=args.min_dist,
                        max_dist=args.max_dist, bin_deg=args.bin_deg,
                        pairs_per_bin=args.pairs_per_bin, seed=args.seed,
                        synthetic_roll=args.synthetic_roll, min_covisible=args.min_covisible,
                        max_keypoints=args.max_keypoints, resize_max=args.resize_max,
                        camera_model=args.camera_model, device=args.device)
    data = build(args.images, args.output, opts, sfm_dir=args.sfm_dir, overwrite_sfm=args.overwrite)
    m = data["meta"]
    print(bev_counts_table(m))
    print(f"{m['num_pairs']} pairs ({m['num_synthetic_pairs']} synthetic) from "
          f"{m['num_candidates']} candidates; wrote {args.output}/bev.json")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from .bev import evaluate
    from .tables import bev_summary_table

    results = evaluate(args.bev, args.features, args.output, max_keypoints=args.max_keypoints,
                       device=args.device, max_pairs=args.max_pairs, num_pictures=args.pictures,
                       progress=not args.no_progress, cache_dir=args.cache_dir,
                       workers=args.workers)
    print(bev_summary_table(results))
    print(f"wrote {args.output}/results.json and {args.output}/curves.png")
    return 0
