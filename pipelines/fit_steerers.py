"""Fit and ship the steerers of the product's extractors, every fit measured on held-out points.

For each extractor, the quarter-turn descriptors of 16 training photos (8 of seneca, 8 of
lewis, spread over each survey; never caliterra) are collected once (cached under OUT), then
four steerers are fitted (Procrustes / least squares x separate S_k / powers of one S) and
scored on the points of held-out photos. The best by mean held-out cosine is shipped to
``drkf_sfm/models/weights/steerers/FEATURES.npz`` with its card; ``OUT/fits.json`` holds all::

    python pipelines/fit_steerers.py --features aliked-n16rot,drkf --output outputs/steerers
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from drkf_sfm.atomic import write_json
from drkf_sfm.features.extractors import available_extractors, get_extractor
from drkf_sfm.steerers.cli import photo_files
from drkf_sfm.steerers.fit import METHODS, SHAPES, collect, fit
from drkf_sfm.steerers.steerer import STEERERS_DIR

SURVEYS = ("../shared/datasets/seneca/images", "../shared/datasets/lewis/images")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--features", default="aliked-n16rot,drkf")
    p.add_argument("--output", type=Path, default=Path("outputs/steerers"))
    p.add_argument("--photos-per-survey", type=int, default=8)
    p.add_argument("--points", type=int, default=1024)
    p.add_argument("--size", type=int, default=1024)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--order", type=int, choices=(4, 8), default=4)
    p.add_argument("--no-ship", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    photos = [f for s in SURVEYS for f in photo_files([Path(s)], args.photos_per_survey)]
    args.output.mkdir(parents=True, exist_ok=True)
    fits_path = args.output / "fits.json"
    fits = json.loads(fits_path.read_text()) if fits_path.is_file() else {}
    for name in args.features.split(","):
        if not available_extractors().get(name):
            print(f"skipping {name}: not available here")
            continue
        cache = args.output / f"{name}-views-{args.size}-{args.points}" \
            f"{'' if args.order == 4 else f'-c{args.order}'}.npz"
        if cache.is_file():
            with np.load(cache) as z:
                views = [z[k] for k in sorted(z.files, key=int)]
        else:
            ex = get_extractor(name, max_keypoints=args.points, device="cpu")
            views = collect(ex, photos, size=args.size, max_points=args.points, order=args.order)
            np.savez(cache, **{str(i): v for i, v in enumerate(views)})
        results = {}
        for method in METHODS:
            for shape in SHAPES:
                steerer, report = fit(views, name, method, shape)
                results[f"{method}/{shape}"] = (steerer, report)
                print(name, method, shape, "held-out cosine unsteered", report["cosine_unsteered"],
                      "steered", report["cosine_steered"], flush=True)
        best = max(results, key=lambda k: np.mean(results[k][1]["cosine_steered"]))
        fits[name if args.order == 4 else f"{name}-c{args.order}"] = \
            {k: r for k, (_, r) in results.items()} | {"chosen": best}
        write_json(fits_path, fits)
        if not args.no_ship:
            steerer = results[best][0]
            steerer.card.update({"data": list(SURVEYS), "photos": [f.name for f in photos],
                                 "size": args.size, "points_per_photo": args.points,
                                 "chosen_over": {k: r["cosine_steered"] for k, (_, r) in results.items()},
                                 "command": "python pipelines/fit_steerers.py " + " ".join(sys.argv[1:])})
            print("shipped", steerer.save(STEERERS_DIR / f"{name}.npz"), best)


if __name__ == "__main__":
    main()
