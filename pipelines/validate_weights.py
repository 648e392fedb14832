"""Held-out validation of any weights: keypoint MMA at 1 and 3 px, upright and rotated.

    python pipelines/validate_weights.py WEIGHTS.pt|NAME [...] [--threads 1]

The metric of the model card (``drkf_sfm.train.validate.held_out_metrics``: 32 generated pairs of
every 10th seneca/lewis photo, which training never sees, 512 keypoints, mutual NN), for
comparing a run against the shipped models without re-running the recipe.
"""

from __future__ import annotations

import argparse
import json
import sys

import torch

from drkf_sfm.errors import UserError
from drkf_sfm.models import load_model
from drkf_sfm.train.data import default_train_dirs, load_images
from drkf_sfm.train.validate import describe, held_out_metrics


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("weights", nargs="+", help="shipped name (drkf, base) or a .pt file")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    val = load_images(default_train_dirs(), split="val")
    out = {}
    for w in args.weights:
        try:
            model = load_model(w)
        except (UserError, FileNotFoundError, OSError) as e:
            print(f"validate_weights: error: {w}: {e}", file=sys.stderr)
            return 2
        out[w] = held_out_metrics(model, val)
        print(f"{w}: {describe(out[w])}", flush=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
