"""``drkf-sfm train``: one training stage (the full recipe is pipelines/train_drkf.py)."""

from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path

from ..errors import UserError
from .loop import STAGES, TrainConfig, train


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train one stage: base, rkf, dbase or drkf",
                       description="Train one stage. Resumes from OUTPUT/checkpoint.pt if present.")
    d = TrainConfig()
    p.add_argument("--stage", choices=list(STAGES), required=True)
    p.add_argument("--output", type=Path, required=True, help="run folder (checkpoint, log, model.pt)")
    p.add_argument("--images", type=Path, nargs="*", default=[],
                   help="training image folders (default: ../shared/datasets/{seneca,lewis}/images)")
    p.add_argument("--teacher", default="", help="trained base weights; MOFA of it is the teacher")
    p.add_argument("--teacher-targets", type=Path, default=None,
                   help="stored peer-teacher targets (peer stages; pipelines/teacher_targets.py)")
    p.add_argument("--desc-head", choices=["dense", "point"], default=d.desc_head,
                   help="descriptor head: dense 1/8 map (default) or per-point multi-scale MLP")
    p.add_argument("--init", default="", help="start from these trained weights (students: the base)")
    p.add_argument("--fine-detector", action=argparse.BooleanOptionalAction, default=d.fine_detector,
                   help="the full-resolution detector branch (default on)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or auto")
    for name in ("iterations", "batch_size", "crop", "threads", "seed", "checkpoint_every"):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=getattr(d, name))
    for name in ("lr", "lambda1", "lambda2", "w_rep", "w_peak", "w_loc"):
        p.add_argument("--" + name.replace("_", "-"), type=float, default=getattr(d, name))
    p.add_argument("--fusion", choices=["sum", "learned"], default=d.fusion)
    p.add_argument("--fusion-init", choices=["asym", "equal"], default=d.fusion_init)
    p.add_argument("--desc-loss", choices=["infonce", "triplet"], default=d.desc_loss)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    names = {f.name for f in fields(TrainConfig)}
    values = {k: v for k, v in vars(args).items() if k in names}
    values["output"] = str(args.output)
    values["images"] = [str(p) for p in args.images]
    values["teacher_targets"] = str(args.teacher_targets) if args.teacher_targets else ""
    for d in args.images:
        if not d.is_dir():
            raise UserError(f"training image folder {d} does not exist")
    if STAGES[args.stage][1] == "mofa" and not args.teacher:
        raise UserError(f"stage {args.stage} is distilled: pass --teacher BASE_WEIGHTS.pt")
    if STAGES[args.stage][1] == "peer" and not (args.teacher_targets and args.teacher_targets.is_dir()):
        raise UserError(f"stage {args.stage} needs --teacher-targets DIR "
                        "(made by pipelines/teacher_targets.py)")
    if args.init and not Path(args.init).exists():
        raise UserError(f"init weights {args.init} not found")
    if args.teacher and not Path(args.teacher).exists():
        raise UserError(f"teacher weights {args.teacher} not found")
    try:
        path = train(TrainConfig(**values))
    except (FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from e
    print(f"deployed weights: {path}")
    return 0
