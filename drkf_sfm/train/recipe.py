"""What the training recipes share: run a stage once (resume it, or set it aside and train it
again when its settings changed), and write the model card next to the shipped weights."""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from .data import default_train_dirs, load_images
from .loop import TrainConfig, train
from .teacher import TargetStore, compute_targets


def prepare(output: Path, threads: int, scales, device: str = "cpu", turns: int = 4):
    """What the peer-teacher recipes start from: torch threads set, the training and held-out
    photos of the default folders, and the teacher's targets at ``scales`` in
    ``output/teacher``, the missing ones made (``turns`` 4: MOFA, v2; 1: upright, v3).
    Returns (train photos, held-out photos, folders, target store)."""
    torch.set_num_threads(threads)
    dirs = default_train_dirs()
    train_images, val_images = load_images(dirs, split="train"), load_images(dirs, split="val")
    print(f"{len(train_images)} training photos, {len(val_images)} held out, from {[str(d) for d in dirs]}")
    store = TargetStore(Path(output) / "teacher")
    missing = sum(not store.has(g, s) for s in scales for g in train_images)
    if missing:
        print(f"teacher: {missing} target files to make ({'MOFA over' if turns > 1 else 'upright'} the peer)")
        compute_targets(train_images, store, scales, device=device, turns=turns)
    return train_images, val_images, dirs, store


def run_stage(name: str, stage: str, root: Path, common: dict, images, on_checkpoint=None,
              **over) -> Path:
    """Train run ``root/name`` (stage ``stage``) to completion; returns its ``model.pt``.

    A run made with other settings is not resumed (nor reused): it is set aside (never
    deleted) and trained again; where and how fast it ran does not define the model, and a
    setting the checkpoint predates counts as its default.
    """
    cfg = TrainConfig(stage=stage, output=str(root / name), **{**common, **over})
    done, ckpt = root / name / "model.pt", root / name / "checkpoint.pt"
    if ckpt.exists():
        state = torch.load(ckpt, weights_only=False)
        run_only = ("output", "threads", "device", "checkpoint_every", "amp", "loader_workers", "time_limit_s")
        then = {**asdict(TrainConfig()), **state["config"]}
        if cfg.time_limit_s > 0 and then["time_limit_s"] > 0:
            cfg.iterations = then["iterations"]  # the schedule that run fitted to its time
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
    path = train(cfg, images=images, on_checkpoint=on_checkpoint)
    print(f"[{name}] trained in {time.time() - t:.0f} s -> {path}")
    return path


def train_seconds(run_dir: Path) -> float | None:
    """Total training time of a run (its log survives resumes)."""
    log = Path(run_dir) / "log.csv"
    lines = log.read_text().strip().splitlines() if log.is_file() else []
    return float(lines[-1].split(",")[1]) if len(lines) > 1 else None


def model_meta(weights: Path, replace: dict[str, str] | None = None) -> dict[str, Any]:
    """The ``meta`` of a trained weights file for the model card, without machine paths."""
    meta = torch.load(weights, weights_only=True)["meta"]
    meta["config"] = {k: v for k, v in meta["config"].items() if k not in ("images", "output")}
    for key, label in (replace or {}).items():
        if meta["config"].get(key):
            meta["config"][key] = label
    meta["train_seconds_total"] = train_seconds(Path(weights).parent) or meta.get("train_seconds_this_run")
    return meta


def hardware(device: str) -> str:
    return f"{platform.machine()} {platform.processor() or ''}, {torch.get_num_threads()} threads, device {device}"


def update_card(path: Path, entries: dict[str, dict[str, Any]]) -> Path:
    """Set the model card's entry of each shipped weights name, keeping the others (each
    recipe ships its own weights: ``{"weights": {name: {recipe, command, data, ...}}}``)."""
    try:
        card = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        card = {}
    card.setdefault("weights", {}).update(entries)
    card["weights"] = dict(sorted(card["weights"].items()))
    Path(path).write_text(json.dumps(card, indent=2, default=str) + "\n")
    return Path(path)
