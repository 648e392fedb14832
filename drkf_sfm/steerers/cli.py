"""``drkf-sfm fit-steerer``: fit a steerer to an extractor's descriptor from training photos."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from ..errors import UserError

def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit-steerer", help="fit a steerer (descriptor map for quarter turns) to an extractor",
        description="Describe the extractor's keypoints of each photo in its four exact quarter "
                    "turns and fit the linear maps between them; reports held-out cosines. "
                    "Never fit on the photos you evaluate on.")
    p.add_argument("images", nargs="+", type=Path, help="training photos or folders of them")
    p.add_argument("--features", required=True, help="extractor name (e.g. aliked-n16rot, drkf)")
    p.add_argument("--output", "-o", type=Path, required=True, help="steerer .npz (its card: .json beside it)")
    p.add_argument("--method", choices=("procrustes", "lstsq"), default="procrustes",
                   help="orthogonal Procrustes (default, norm-preserving) or least squares")
    p.add_argument("--shape", choices=("separate", "powers"), default="separate",
                   help="separate S_90, S_180, S_270 (default) or one S and its powers")
    p.add_argument("--order", type=int, choices=(4, 8), default=4,
                   help="steps in a turn: 4 (quarter turns, exact, default) or 8 (45 degrees; the "
                        "odd steps turned on an expanded canvas)")
    p.add_argument("--max-photos", type=int, default=16, help="photos used, spread over the list (default 16)")
    p.add_argument("--points", type=int, default=1024, help="keypoints per photo (default 1024)")
    p.add_argument("--size", type=int, default=1024, help="long side the photos are shrunk to (default 1024)")
    p.add_argument("--holdout", type=float, default=0.2, help="share of photos held out (default 0.2)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    p.set_defaults(func=run)


def photo_files(paths: list[Path], limit: int) -> list[Path]:
    """The photos of ``paths`` (files, or folders read as the pipeline reads them), at most
    ``limit`` spread evenly over the list."""
    from ..features.images import list_images

    files = []
    for p in paths:
        if p.is_dir():
            files += [p / name for name in list_images(p)]
        elif p.is_file():
            files.append(p)
        else:
            raise UserError(f"{p} does not exist")
    if len(files) < 2:
        raise UserError("fit-steerer needs at least 2 photos")
    if limit and len(files) > limit:  # spread over the list: every part of every survey
        step = len(files) / limit
        files = [files[int(i * step)] for i in range(limit)]
    return files


def run(args: argparse.Namespace) -> int:
    from ..features.extractors import get_extractor
    from .fit import collect, fit

    photos = photo_files(args.images, args.max_photos)
    extractor = get_extractor(args.features, max_keypoints=args.points, device=args.device)
    views = collect(extractor, photos, size=args.size, max_points=args.points, order=args.order)
    steerer, report = fit(views, args.features, args.method, args.shape, args.holdout)
    steerer.card.update({
        "data": sorted({str(p.parent) for p in photos}), "photos": [p.name for p in photos],
        "size": args.size, "points_per_photo": args.points,
        "command": "drkf-sfm " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["fit-steerer"]
        else f"drkf-sfm fit-steerer --features {args.features} ..."})
    out = steerer.save(args.output)
    turns = "/".join(str(t) for t in report["turns_deg"])
    print(f"cosine of the same point across {turns} deg, held-out points ({report['points_held_out']}):")
    print(f"  unsteered {report['cosine_unsteered']}")
    print(f"  steered   {report['cosine_steered']}")
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0
