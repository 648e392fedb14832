"""Time one iteration of the CPU distillation recipe with whichever ``drkf_sfm`` is imported.

    python pipelines/time_train_step.py [--steerer aliked-n16rot] [--threads 2] [--steps 8]
    git worktree add ../drkf-v2-code 0cf1091      # the code drkf v2 was trained with (beside ../shared)
    PYTHONPATH=../drkf-v2-code python pipelines/time_train_step.py

Only the training API that every version since drkf v2 has is used (``TrainConfig``,
``Trainer.step``), so the same command times the code of any commit on the same machine: the
recipe's batch (8 pairs of 224 px crops, point head, localisation term, started from ``drkf``)
on the stored teacher targets. ``--steerer ''`` is v2's invariant objective, a steerer name
v3's. ``--loader-workers 1`` makes the batches in a worker process, as the GPU recipe does.
``--crop`` and ``--teacher-points`` time the recipe's cheaper settings (the points whose
descriptors are distilled are most of the point head's cost). Prints the median and fastest of
``--steps`` timed iterations after two warm-up ones.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

import drkf_sfm
from drkf_sfm.train.data import default_train_dirs, load_images
from drkf_sfm.train.loop import TrainConfig, Trainer
from drkf_sfm.train.teacher import TargetStore


def recipe_trainer(targets: str, threads: int, steerer: str = "", loader_workers: int = 0,
                   **changes) -> Trainer:
    """A trainer of the CPU recipe's batch on the training photos whose targets exist at scale
    1.0; ``changes``: recipe settings to time otherwise (``crop``, ``teacher_points``...)."""
    torch.set_num_threads(threads)
    targets = str(Path(targets).resolve())
    store = TargetStore(targets)
    images = [g for g in load_images(default_train_dirs(), split="train") if store.has(g, 1.0)]
    settings = dict(stage="drkf-peer", teacher_targets=targets, desc_head="point", w_loc=1.0,
                    init="drkf", batch_size=8, crop=224, threads=threads, teacher_scales=[1.0],
                    base_scale=[0.6, 1.0], scale_range=[0.75, 1.4], iterations=1000)
    if steerer:  # older code has no steered objective: set only what is asked
        settings["teacher_steerer"] = steerer
    if loader_workers:
        settings["loader_workers"] = loader_workers
    settings.update(changes)
    return Trainer(TrainConfig(**settings), images)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--targets", default="runs/v3/teacher")
    p.add_argument("--steerer", default="", help="a steerer name for v3's objective; '' for v2's")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--loader-workers", type=int, default=0)
    p.add_argument("--crop", type=int, help="crop side (default: the recipe's 224)")
    p.add_argument("--teacher-points", type=int,
                   help="teacher keypoints a view whose descriptors are distilled (default: all)")
    args = p.parse_args()
    changes = {k: v for k, v in (("crop", args.crop), ("teacher_points", args.teacher_points)) if v}
    trainer = recipe_trainer(args.targets, args.threads, args.steerer, args.loader_workers, **changes)
    if args.loader_workers:
        from drkf_sfm.train.budget import batches

        made = batches(trainer)
        step = lambda: trainer.step(next(made))  # noqa: E731
    else:
        step = trainer.step
    for _ in range(2):
        step()
    times = []
    for _ in range(args.steps):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    times.sort()
    print(f"{Path(drkf_sfm.__file__).parent}: {times[len(times) // 2]:.3f} s median, {times[0]:.3f} s fastest "
          f"of {args.steps} iterations; {args.threads} threads, {len(trainer.data.images)} photos, "
          f"{'steered (v3)' if args.steerer else 'invariant (v2)'} objective, {args.loader_workers} loader workers"
          + "".join(f", {k} {v}" for k, v in changes.items()))


if __name__ == "__main__":
    main()
