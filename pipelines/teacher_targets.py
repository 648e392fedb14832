"""Peer-teacher targets on every training photo and scale: ALIKED-n16rot upright (DRKF v3,
``--turns 1``) or its MOFA over four quarter turns (DRKF v2, ``--turns 4``).

    python pipelines/teacher_targets.py --output runs/v3/teacher --turns 1 [--shard I N] [--threads 1]

Runs in the core install (the project's ALIKED port). Each (photo, scale) is one ``.npz``
written atomically, so the run resumes and N processes (``--shard 0 N`` ... ``--shard N-1 N``)
can share it. About 3.7 s per 1200 x 900 photo upright on two threads (four times that for MOFA).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from drkf_sfm.train.data import default_train_dirs, load_images
from drkf_sfm.train.teacher import TEACHER_SCALES, TargetStore, compute_targets


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--output", type=Path, default=Path("runs/v2/teacher"))
    p.add_argument("--images", type=Path, nargs="*", default=[], help="extra training folders")
    p.add_argument("--shard", type=int, nargs=2, default=(0, 1), metavar=("I", "N"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--turns", type=int, choices=(1, 4), default=4,
                   help="1: the upright peer (v3); 4: MOFA over quarter turns (v2)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    images = load_images(default_train_dirs() + list(args.images), split="train")
    made = compute_targets(images, TargetStore(args.output), TEACHER_SCALES, tuple(args.shard), args.device,
                           turns=args.turns)
    print(f"{made} target files written to {args.output} ({len(images)} photos x {len(TEACHER_SCALES)} scales)")


if __name__ == "__main__":
    main()
