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

``--ship`` copies the deployed ``base`` and ``drkf`` (as ``drkf-v1``) weights into
drkf_sfm/models/weights/ and writes their model card entries with the held-out validation metric of each run.

Students (drkf, dbase, base-ft) add the keypoint reprojection term (``w_loc``) to L_ori; it
sharpened held-out keypoint MMA@1 px from 0.18 to 0.27 (docs/results.md, "Training ablation"). A stage whose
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
import shutil
import sys
from pathlib import Path

import torch

from drkf_sfm.models import MOFA, WEIGHTS_DIR, load_model
from drkf_sfm.train.data import default_train_dirs, load_images
from drkf_sfm.train.recipe import hardware, model_meta, run_stage, update_card
from drkf_sfm.train.validate import describe, held_out_metrics

RECIPES = {
    # base from scratch; students start from base (see docs/method.md, "Stages"); ablation runs are short
    "cpu": dict(base_iterations=2000, student_iterations=600, ablation_iterations=300,
                batch_size=8, crop=160, threads=2, fine_detector=True, w_loc=1.0),
    "gpu": dict(base_iterations=20000, student_iterations=10000, ablation_iterations=5000,
                batch_size=16, crop=256, threads=8, fine_detector=True, w_loc=1.0),
}


def stage_plan(recipe: dict, teacher: str) -> dict[str, tuple[str, dict]]:
    """Run name -> (stage, options). ``teacher`` is the trained base weights."""
    # students add the keypoint reprojection term to L_ori (docs/results.md, "Training ablation"); base, the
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


# run -> the shipped weights name (this recipe made the first DRKF weights, now "drkf-v1";
# "drkf" is the v2 student of pipelines/train_drkf_v2.py)
SHIPPED = {"base": "base", "drkf": "drkf-v1"}
ABLATION = ("dbase", "base-ft", "base-short", "rkf-asym", "rkf-equal", "rkf-sum")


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
        common_entry = {"recipe": f"train_drkf.py --recipe {args.recipe}", "recipe_settings": recipe,
                        "command": " ".join(["python", "pipelines/train_drkf.py", *sys.argv[1:]]),
                        "data": [os.path.relpath(d, Path(__file__).resolve().parents[1]) for d in dirs],
                        "hardware": hardware(args.device)}
        entries = {}
        for run, shipped in SHIPPED.items():
            shutil.copyfile(runs[run], WEIGHTS_DIR / f"{shipped}.pt")
            entries[shipped] = {**common_entry, "run": run, "validation": metrics[run],
                                "validation_all_runs": metrics,
                                "meta": model_meta(runs[run], {"teacher": "base (MOFA, N=4)", "init": "base"})}
        update_card(WEIGHTS_DIR / "MODEL_CARD.json", entries)
        print(f"shipped {sorted(entries)} to {WEIGHTS_DIR}")


if __name__ == "__main__":
    main()
