"""``drkf-sfm extract``: a thin argparse front end to ``features.extract.main``."""

from __future__ import annotations

import argparse
from pathlib import Path



def register(subparsers) -> None:
    """Add the ``extract`` sub-command."""
    from .extractors import describe

    p = subparsers.add_parser(
        "extract", help="extract local features from an image folder into an HDF5 file",
        description="Extract local features (hloc features.h5 layout). Re-running the same "
                    "command resumes; images already in the file are skipped.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="features:\n" + "\n".join(f"  {k:14s} {v}" for k, v in describe().items())
               + "\n  PATH.pt        a weights file for the DRKF network")
    p.add_argument("images", type=Path, help="image folder (searched recursively)")
    p.add_argument("--output", "-o", type=Path, required=True, help="features .h5 file")
    p.add_argument("--features", required=True, metavar="CONF", help="extractor (see below)")
    p.add_argument("--resize-max", type=int, default=1600,
                   help="shrink images so the long side is at most this (0: never; default 1600)")
    p.add_argument("--max-keypoints", type=int, default=4096, help="keypoints per image (default 4096)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    p.add_argument("--overwrite", action="store_true", help="start the file afresh")
    from ..executor import add_arguments

    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..executor import get_executor
    from .extract import main

    with get_executor(args.executor, args.cluster, args.workers) as executor:
        main(args.features, args.images, args.output, resize_max=args.resize_max or None,
             max_keypoints=args.max_keypoints, device=args.device, overwrite=args.overwrite,
             executor=executor)
    return 0
