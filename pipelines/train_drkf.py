"""The whole DRKF training recipe: base -> MOFA(base) teacher -> distilled RKF student (drkf).

    python pipelines/train_drkf.py --recipe cpu [--ablation] [--ship]

Stages (paper, "DRKF"): (1) train ``base`` with 0-360 degree homography augmentation;
(2) freeze MOFA(base), N = 4, as the teacher; (3) train the ``rkf`` student with
L_ori + lambda2 * L_dis, starting from the base weights (branch weights (1, 0, 0, 0)); (4)
deploy() (fold the RKF branches) and save. ``--ablation`` also trains, from the same start and
for the same budget, ``dbase`` (base distilled from MOFA) and ``base-ft`` (no distillation: the
control for the extra iterations), and from scratch at a short budget ``base-short`` against the
RKF fusion variants ``rkf-asym`` (learned, init (1, .1, .1, .1)), ``rkf-equal`` (learned, equal
init) and ``rkf-sum`` (the paper's sum). Every stage resumes from its checkpoint, so re-running
the same command continues an interrupted recipe; ``--only NAME`` runs one stage (to run several
at once).

``--ship`` copies the deployed ``base`` and ``drkf`` weights into drkf_sfm/models/weights/ and
writes the model card with the held-out validation metric of each run.

Students (drkf, dbase, base-ft) add the keypoint reprojection term (``w_loc``) to L_ori; it
sharpened held-out keypoint MMA@1 px from 0.18 to 0.27 (README, "Training"). A stage whose
checkpoint was made with other settings is trained again, not resumed.

Recipes: ``cpu`` sizes the run for a 2-core machine (base + drkf about 30 min at 2 threads,
about 70 min of training in all with ``--ablation``);
``gpu`` trains 10x (base) to 17x (students) longer on bigger batches and crops (use
``--device cuda``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

from drkf_sfm.models import MOFA, WEIGHTS_DIR, load_model
from drkf_sfm.train.data import default_train_dirs, load_images
from drkf_sfm.train.loop import TrainConfig, train
from drkf_sfm.train.validate import describe, held_out_metrics

RECIPES = {
    # base from scratch; students start from base (see README, "Training"); ablation runs are short
    "cpu": dict(base_iterations=2000, student_iterations=600, ablation_iterations=300,
                batch_size=8, crop=160, threads=2, fine_detector=True, w_loc=1.0),
    "gpu": dict(base_iterations=20000, student_iterations=10000, ablation_iterations=5000,
                batch_size=16, crop=256, threads=8, fine_detector=True, w_loc=1.0),
}


def stage_plan(recipe: dict, teacher: str) -> dict[str, tuple[str, dict]]:
    """Run name -> (stage, options). ``teacher`` is the trained base weights."""
    # students add the keypoint reprojection term to L_ori (README, "Training"); base, the
    # teacher, and the from-scratch fusion ablation are trained without it
    stu = {"iterations": recipe["student_iterations"], "init": teacher, "w_loc": recipe["w_loc"]}
    abl = {"iterations": recipe["ablation_iterations"]}
    return {
        "base": ("base", {"iterations": recipe["base_iterations"]}),
        # the shipped model: RKF student, learned fusion, distilled from MOFA(base)
        "drkf": ("drkf", {**stu, "teacher": teacher, "fusion": "learned"}),
        # ablation at the student budget: same start, with and without distillation / RKF
        "dbase": ("dbase", {**stu, "teacher": teacher}),
        "base-ft": ("base", stu),
        # ablation from scratch at a short budget: the RKF fusion variants against base
        "base-short": ("base", abl),
        "rkf-asym": ("rkf", {**abl, "fusion": "learned", "fusion_init": "asym"}),
        "rkf-equal": ("rkf", {**abl, "fusion": "learned", "fusion_init": "equal"}),
        "rkf-sum": ("rkf", {**abl, "fusion": "sum"}),
    }


SHIPPED = ("base", "drkf")
ABLATION = ("dbase", "base-ft", "base-short", "rkf-asym", "rkf-equal", "rkf-sum")


def run_stage(name: str, stage: str, root: Path, common: dict, images, **over) -> Path:
    cfg = TrainConfig(stage=stage, output=str(root / name), **{**common, **over})
    done = root / name / "model.pt"
    ckpt = root / name / "checkpoint.pt"
    if ckpt.exists():
        state = torch.load(ckpt, weights_only=False)
        # a run made with other settings is not resumed (nor reused): it is set aside (never
        # deleted) and trained again; where and how fast it ran does not define the model, and
        # a setting the checkpoint predates counts as its default
        run_only = ("output", "threads", "device", "checkpoint_every")
        then = {**asdict(TrainConfig()), **state["config"]}
        now = asdict(cfg)
        changed = sorted(k for k in now if k not in run_only and then.get(k) != now[k])
        if changed:
            aside = root / f"{name}.replaced-{time.strftime('%Y%m%d-%H%M%S')}"
            (root / name).rename(aside)
            print(f"[{name}] settings changed ({', '.join(changed)}): the old run is in {aside}; "
                  "training it again")
        elif done.exists() and state["step"] >= cfg.iterations:
            print(f"[{name}] already trained: {done}")
            return done
    t = time.time()
    path = train(cfg, images=images)
    print(f"[{name}] trained in {time.time() - t:.0f} s -> {path}")
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--recipe", choices=list(RECIPES), default="cpu")
    p.add_argument("--output", type=Path, default=Path("runs"))
    p.add_argument("--images", type=Path, nargs="*", default=[], help="extra training folders")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, help="CPU threads (default: the recipe's)")
    p.add_argument("--only", help="train just this run of the plan (to run stages in parallel)")
    p.add_argument("--ablation", action="store_true", help="also train rkf, dbase and fusion variants")
    p.add_argument("--ship", action="store_true", help="copy base and drkf weights into the package")
    args = p.parse_args()

    recipe = dict(RECIPES[args.recipe])
    if args.threads:
        recipe["threads"] = args.threads
    common = {k: recipe[k] for k in ("batch_size", "crop", "threads", "fine_detector")}
    common["device"] = args.device
    dirs = default_train_dirs() + list(args.images)
    train_images = load_images(dirs, split="train")
    val_images = load_images(dirs, split="val")
    print(f"training on {len(train_images)} images from {[str(d) for d in dirs]}; "
          f"{len(val_images)} held out for validation")

    teacher = str(args.output / "base" / "model.pt")
    plan = stage_plan(recipe, teacher)
    names = [args.only] if args.only else [*SHIPPED, *(ABLATION if args.ablation else ())]
    runs = {}
    for name in names:
        stage, over = plan[name]
        runs[name] = run_stage(name, stage, args.output, common, train_images, **over)
    if args.only:
        return
    base_cfg = recipe
    torch.set_num_threads(base_cfg["threads"])
    metrics = {}
    models = {k: load_model(str(v)) for k, v in runs.items()}
    models["mofa(base)"] = MOFA(models["base"], 4)
    for k, m in models.items():
        metrics[k] = held_out_metrics(m, val_images)
        print(f"{k:12s} held-out keypoint {describe(metrics[k])}")
    (args.output / "validation.json").write_text(json.dumps(metrics, indent=2))

    if args.ship:
        WEIGHTS_DIR.mkdir(parents=True, exist_ok=True)
        card = {"data": [os.path.relpath(d, Path(__file__).resolve().parents[1]) for d in dirs],
                "recipe": args.recipe, "recipe_settings": recipe,
                "command": " ".join(["python", "pipelines/train_drkf.py", *sys.argv[1:]]),
                "hardware": f"{platform.machine()} {platform.processor() or ''}, "
                            f"{torch.get_num_threads()} threads, device {args.device}",
                "validation": metrics, "models": {}}
        for name in SHIPPED:
            shutil.copyfile(runs[name], WEIGHTS_DIR / f"{name}.pt")
            meta = torch.load(runs[name], weights_only=True)["meta"]
            meta["config"] = {k: v for k, v in meta["config"].items() if k not in ("images", "output")}
            meta["config"]["teacher"] = meta["config"]["teacher"] and "base (MOFA, N=4)"
            meta["config"]["init"] = meta["config"]["init"] and "base"
            log = Path(runs[name]).parent / "log.csv"
            lines = log.read_text().strip().splitlines() if log.is_file() else []
            meta["train_seconds_total"] = (float(lines[-1].split(",")[1]) if len(lines) > 1
                                           else meta.get("train_seconds_this_run"))
            card["models"][name] = meta
        (WEIGHTS_DIR / "MODEL_CARD.json").write_text(json.dumps(card, indent=2, default=str))
        print(f"shipped {sorted(card['models'])} to {WEIGHTS_DIR}")


if __name__ == "__main__":
    main()
