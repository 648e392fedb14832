"""``drkf-sfm pairs`` and ``drkf-sfm match``: thin argparse front ends."""

from __future__ import annotations

import argparse
from pathlib import Path

from .pairs import STRATEGIES


def register(subparsers) -> None:
    """Add the ``pairs`` and ``match`` sub-commands."""
    p = subparsers.add_parser(
        "pairs", help="choose the image pairs to match (GPS neighbours, exhaustive, sequential)",
        description="Write a pairs file (one 'a b' per line, names relative to IMAGES).")
    p.add_argument("images", type=Path, help="image folder (searched recursively)")
    p.add_argument("--output", "-o", type=Path, required=True, help="pairs .txt file")
    p.add_argument("--strategy", choices=STRATEGIES, default="gps",
                   help="gps: EXIF GPS nearest neighbours (default); exhaustive: all pairs; "
                        "sequential: each image with the next --overlap images")
    p.add_argument("--num-neighbors", type=int, default=20,
                   help="gps: neighbours per image (0: all within --radius; default 20)")
    p.add_argument("--radius", type=float, default=None, metavar="METRES",
                   help="gps: only pair cameras closer than this")
    p.add_argument("--use-altitude", action="store_true",
                   help="gps: 3-D distances with the EXIF altitude (default: horizontal, since "
                        "drone altitude drifts over a flight)")
    p.add_argument("--overlap", type=int, default=10, help="sequential: window (default 10)")
    p.set_defaults(func=run_pairs)

    from .confs import DEFAULT, conf_names

    m = subparsers.add_parser(
        "match", help="match features of image pairs (mutual nearest neighbours)",
        description="Match the features of each pair into an hloc matches.h5 (default: mutual "
                    "nearest neighbours). Re-running the same command resumes; pairs already "
                    "in the file are skipped.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="matchers:\n" + "\n".join(f"  {k:16s} {v}" for k, v in conf_names().items()))
    m.add_argument("--features", type=Path, required=True, help="features .h5 (drkf-sfm extract)")
    m.add_argument("--pairs", type=Path, required=True, help="pairs .txt (drkf-sfm pairs)")
    m.add_argument("--output", "-o", type=Path, required=True, help="matches .h5 file")
    m.add_argument("--matcher", default=DEFAULT, metavar="CONF",
                   help=f"matcher conf or plug-in matcher (see below; default {DEFAULT})")
    m.add_argument("--ratio", type=float, default=None, help="Lowe ratio test threshold, e.g. 0.9")
    m.add_argument("--max-distance", type=float, default=None,
                   help="largest L2 distance between unit descriptors (0..2), e.g. 0.7")
    m.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    m.add_argument("--overwrite", action="store_true", help="start the file afresh")
    from ..executor import add_arguments

    add_arguments(m)
    m.set_defaults(func=run_match)


def run_pairs(args: argparse.Namespace) -> int:
    from .pairs import main

    main(args.images, args.output, strategy=args.strategy, num_neighbors=args.num_neighbors,
         radius_m=args.radius, overlap=args.overlap, use_altitude=args.use_altitude)
    return 0


def run_match(args: argparse.Namespace) -> int:
    from .confs import make_conf
    from .match import main

    settings = {k: v for k, v in (("ratio", args.ratio), ("max_distance", args.max_distance))
                if v is not None}
    from ..executor import get_executor

    with get_executor(args.executor, args.cluster, args.workers) as executor:
        main(make_conf(args.matcher, **settings), args.pairs, args.features, args.output,
             device=args.device, overwrite=args.overwrite, executor=executor)
    return 0
