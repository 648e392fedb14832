"""The whole DRKF training recipe: base -> MOFA(base) teacher -> distilled RKF student (drkf).

    python pipelines/train_drkf.py --recipe cpu [--ablation] [--ship]

Stages (paper, "DRKF"): (1) train ``base`` with 0-360 degree homography augmentation;
(2) freeze MOFA(base), N = 4, as the teacher; (3) train the ``rkf`` student with
L_ori + lambda2 * L_dis; (4) deploy() (fold the RKF branches) and save. ``--ablation`` also
trains ``rkf`` (no distillation), ``dbase`` (base student distilled from MOFA) and the RKF
fusion variants (sum fusion, learned fusion with equal init). Every stage resumes from its
checkpoint, so re-running the same command continues an interrupted recipe.

``--ship`` copies the deployed ``base`` and ``drkf`` weights into drkf_sfm/models/weights/ and
writes the model card with the held-out validation metric of each run.

Recipes: ``cpu`` sizes the run for a 2-core machine (about an hour for base + drkf);
``gpu`` trains 8x longer on bigger batches and crops (use ``--device cuda``).
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import torch

from drkf_sfm.models import MOFA, WEIGHTS_DIR, load_model
from drkf_sfm.train.data import default_train_dirs, load_images
from drkf_sfm.train.loop import TrainConfig, train
from drkf_sfm.train.validate import dense_mnn_accuracy

RECIPES = {
    "cpu": dict(iterations=2500, batch_size=8, crop=160, threads=2),
    "gpu": dict(iterations=20000, batch_size=16, crop=256, threads=8),
}


def run_stage(name: str, stage: str, root: Path, base_cfg: dict, images, **over) -> Path:
    cfg = TrainConfig(stage=stage, output=str(root / name), **{**base_cfg, **over})
    done = root / name / "model.pt"
    ckpt = root / name / "checkpoint.pt"
    if done.exists() and ckpt.exists() and torch.load(ckpt, weights_only=False)["step"] >= cfg.iterations:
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
    p.add_argument("--iterations", type=int, help="override the recipe's iterations")
    p.add_argument("--ablation", action="store_true", help="also train rkf, dbase and fusion variants")
    p.add_argument("--ship", action="store_true", help="copy base and drkf weights into the package")
    args = p.parse_args()

    base_cfg = {**RECIPES[args.recipe], "device": args.device}
    if args.iterations:
        base_cfg["iterations"] = args.iterations
    dirs = default_train_dirs() + list(args.images)
    train_images = load_images(dirs, split="train")
    val_images = load_images(dirs, split="val")
    print(f"training on {len(train_images)} images from {[str(d) for d in dirs]}; "
          f"{len(val_images)} held out for validation")

    runs = {"base": run_stage("base", "base", args.output, base_cfg, train_images)}
    teacher = str(runs["base"])
    runs["drkf"] = run_stage("drkf", "drkf", args.output, base_cfg, train_images, teacher=teacher,
                             fusion="learned", fusion_init="asym")
    if args.ablation:
        runs["rkf"] = run_stage("rkf", "rkf", args.output, base_cfg, train_images,
                                fusion="learned", fusion_init="asym")
        runs["dbase"] = run_stage("dbase", "dbase", args.output, base_cfg, train_images, teacher=teacher)
        short = {"iterations": max(200, base_cfg["iterations"] // 4)}
        runs["rkf-sum"] = run_stage("rkf-sum", "rkf", args.output, {**base_cfg, **short}, train_images,
                                    fusion="sum")
        runs["rkf-equal"] = run_stage("rkf-equal", "rkf", args.output, {**base_cfg, **short}, train_images,
                                      fusion="learned", fusion_init="equal")

    torch.set_num_threads(base_cfg["threads"])
    metrics = {}
    models = {k: load_model(str(v)) for k, v in runs.items()}
    models["mofa(base)"] = MOFA(models["base"], 4)
    for k, m in models.items():
        metrics[k] = {"upright": round(dense_mnn_accuracy(m, val_images, rotated=False), 3),
                      "rotated": round(dense_mnn_accuracy(m, val_images, rotated=True), 3)}
        print(f"{k:12s} held-out dense MNN accuracy: upright {metrics[k]['upright']:.3f} "
              f"rotated {metrics[k]['rotated']:.3f}")
    (args.output / "validation.json").write_text(json.dumps(metrics, indent=2))

    if args.ship:
        WEIGHTS_DIR.mkdir(parents=True, exist_ok=True)
        card = {"data": [str(d) for d in dirs], "recipe": args.recipe, "recipe_settings": base_cfg,
                "hardware": f"{platform.machine()} {platform.processor() or ''}, "
                            f"{torch.get_num_threads()} threads, device {args.device}",
                "validation": metrics, "models": {}}
        for name in ("base", "drkf"):
            shutil.copyfile(runs[name], WEIGHTS_DIR / f"{name}.pt")
            meta = torch.load(runs[name], weights_only=True)["meta"]
            card["models"][name] = meta
        (WEIGHTS_DIR / "MODEL_CARD.json").write_text(json.dumps(card, indent=2, default=str))
        print(f"shipped {sorted(card['models'])} to {WEIGHTS_DIR}")


if __name__ == "__main__":
    main()
