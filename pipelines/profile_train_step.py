"""Profile one iteration of the CPU distillation recipe: data, forward and losses, backward, step.

    python pipelines/profile_train_step.py --targets runs/v3/teacher [--steerer aliked-n16rot]
        [--threads 2] [--steps 5] [--crop 160 --teacher-points 128]

Uses the training photos whose teacher targets exist at scale 1.0, the v3 student (point head,
localisation term, started from the shipped ``drkf``), batch 8 of 224 px crops as the ``cpu``
recipe. Prints the mean time of each part over ``--steps`` iterations after two warm-up ones,
then torch.profiler's table of the operators that cost most.
"""

from __future__ import annotations

import argparse
import time

import torch

from drkf_sfm.train.data import batch
from time_train_step import recipe_trainer  # the same recipe batch, built the same way


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--targets", default="runs/v3/teacher")
    p.add_argument("--steerer", default="aliked-n16rot", help="'' for the invariant (v2) student")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--crop", type=int, help="crop side (default: the cpu recipe's 224; cpu-fast: 160)")
    p.add_argument("--teacher-points", type=int, help="teacher keypoints distilled a view (cpu-fast: 128)")
    args = p.parse_args()
    changes = {k: v for k, v in (("crop", args.crop), ("teacher_points", args.teacher_points)) if v}
    tr = recipe_trainer(args.targets, args.threads, args.steerer, **changes)
    cfg = tr.cfg
    for _ in range(2):
        tr.step()
    parts = {"data": 0.0, "forward and losses": 0.0, "backward": 0.0, "optimizer": 0.0}
    for i in range(args.steps):
        t0 = time.perf_counter()
        items = [t.to(tr.device) for t in batch(tr.data, 100 + i, cfg.batch_size)]
        t1 = time.perf_counter()
        terms = tr._peer_losses(*items)
        t2 = time.perf_counter()
        tr.opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        t3 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(tr.model.parameters(), 5.0)
        tr.opt.step()
        t4 = time.perf_counter()
        for k, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            parts[k] += dt / args.steps
    total = sum(parts.values())
    print(f"{len(tr.data.images)} photos, {args.threads} threads, batch {cfg.batch_size} x {cfg.crop} px: "
          f"{total:.2f} s per iteration")
    for k, v in parts.items():
        print(f"  {k:20s} {v:.3f} s  {v / total:5.1%}")
    from torch.profiler import profile
    with profile() as prof:
        tr.step()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()
