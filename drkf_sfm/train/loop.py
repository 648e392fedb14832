"""The training loop for the four stages: base, rkf, dbase (distilled base) and drkf.

Checkpoints hold model, optimizer and step; data is a pure function of (seed, step), so a
resumed run continues exactly as an uninterrupted one would, and worker processes can make
the batches ahead (``loader_workers``) without changing them. ``time_limit_s`` fits the
schedule's length to a time budget after timing the first iterations (the GPU recipe;
``budget``).
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from ..atomic import atomic_path
from ..models import MOFA, DRKFNet, NetConfig, RKFConv2d, build_model, load_model, save_model
from . import budget
from .data import HomographyPairs, batch, default_train_dirs, load_images
from .distill_data import DistillPairs
from .losses import (descriptor_loss, detector_bce, detector_losses, distillation_loss, keypoint_map,
                     localization_loss, repeatability_loss, teacher_descriptor_loss, teacher_score_loss)
from .teacher import TEACHER_SCALES, TargetStore

STAGES = {
    # stage: (variant, teacher): "mofa" = MOFA over trained base weights (--teacher), run live;
    # "peer" = stored targets of MOFA over a pretrained peer (--teacher-targets, train.teacher)
    "base": ("base", None),
    "rkf": ("rkf", None),
    "dbase": ("base", "mofa"),
    "drkf": ("rkf", "mofa"),
    "dbase-peer": ("base", "peer"),
    "drkf-peer": ("rkf", "peer"),
}


@dataclass
class TrainConfig:
    stage: str = "base"
    output: str = "runs/base"
    images: list = field(default_factory=list)  # empty: default training folders
    iterations: int = 3000
    batch_size: int = 8
    crop: int = 160
    lr: float = 1e-3
    seed: int = 0
    device: str = "cpu"
    threads: int = 2
    fusion: str = "learned"
    fusion_init: str = "asym"
    n_rot: int = 4
    fine_detector: bool = True
    desc_loss: str = "infonce"
    lambda1: float = 1.0
    lambda2: float = 1.0
    detector: str = "corners"  # or "r2d2"
    w_det: float = 1.0
    w_rep: float = 1.0
    w_peak: float = 0.5
    w_loc: float = 0.0  # keypoint reprojection (sub-pixel localisation) term; 0 = off
    teacher: str = ""  # weights of the trained base model ("mofa" stages)
    teacher_targets: str = ""  # folder of stored peer-teacher targets ("peer" stages)
    teacher_scales: list = field(default_factory=lambda: list(TEACHER_SCALES))
    # a steerer (name or .npz) of the peer: its targets are steered to each view's rotation and
    # the student learns to be steered by it (DRKF v3); empty: a rotation-invariant student (v2)
    teacher_steerer: str = ""
    # with a steerer: its group average as every view's target and no steering in InfoNCE, i.e.
    # v2's rotation-invariant objective on the steered teacher's sharp targets (for comparison)
    teacher_invariant: bool = False
    # zoom of view 0 relative to the photo, and of view 1 relative to view 0 (data.HomographyPairs)
    base_scale: list = field(default_factory=lambda: [0.4, 1.0])
    scale_range: list = field(default_factory=lambda: [0.6, 1.5])
    desc_head: str = "dense"  # or "point" (NetConfig)
    stages: list = field(default_factory=list)  # network widths; empty: NetConfig's default
    point_hidden: int = NetConfig.point_hidden  # hidden width of the point descriptor head
    # teacher keypoints per view whose descriptors are distilled (the strongest; 0: all, up to
    # distill_data.MAX_TARGETS); the detector's target keeps every one
    teacher_points: int = 0
    init: str = ""  # optional weights to start from
    checkpoint_every: int = 250
    max_side: int = 1200
    amp: bool = False  # bfloat16 autocast of the forward pass and losses (no loss scaling needed)
    loader_workers: int = 0  # processes making batches ahead; 0: in the training loop
    time_limit_s: float = 0.0  # > 0: ``iterations`` shrinks to what fits (see ``fit_iterations``)



def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class Trainer:
    """One stage of training; ``step()`` runs one optimisation step and returns its losses."""

    def __init__(self, cfg: TrainConfig, images=None):
        if cfg.stage not in STAGES:
            raise ValueError(f"unknown stage {cfg.stage!r}; choose from {list(STAGES)}")
        self.cfg = cfg
        torch.manual_seed(cfg.seed)
        self.device = _device(cfg.device)
        variant, self.distilled = STAGES[cfg.stage]
        extra = {"fusion": cfg.fusion, "fusion_init": cfg.fusion_init} if variant == "rkf" else {}
        extra["fine_detector"] = cfg.fine_detector
        extra["desc_head"] = cfg.desc_head
        extra["point_hidden"] = cfg.point_hidden
        if cfg.stages:
            extra["stages"] = [tuple(st) for st in cfg.stages]
        self.model = build_model(variant, n_rot=cfg.n_rot, **extra).to(self.device).train()
        if cfg.init:
            self._init_from(cfg.init)
        self.teacher = None
        if self.distilled == "mofa":
            if not cfg.teacher:
                raise ValueError(f"stage {cfg.stage} needs --teacher (weights of the trained base model)")
            # batch norm folded, channels-last: the same maps in about half the time
            self.teacher = MOFA(load_model(cfg.teacher).for_inference().to(self.device), cfg.n_rot)
            for p in self.teacher.parameters():
                p.requires_grad_(False)
        if images is None:
            dirs = [Path(d) for d in cfg.images] or default_train_dirs()
            images = load_images(dirs, cfg.max_side)
        if self.distilled == "peer":
            if not cfg.teacher_targets:
                raise ValueError(f"stage {cfg.stage} needs --teacher-targets (pipelines/teacher_targets.py)")
            self.steerer = None
            if cfg.teacher_steerer:
                from ..steerers import resolve
                self.steerer = resolve(cfg.teacher_steerer)
                self._steer = torch.from_numpy(self.steerer.matrices).to(self.device)
            self.data = DistillPairs(images, TargetStore(Path(cfg.teacher_targets)), cfg.teacher_scales,
                                     crop=cfg.crop, seed=cfg.seed, base_scale=tuple(cfg.base_scale),
                                     scale_range=tuple(cfg.scale_range), steerer=self.steerer,
                                     invariant=cfg.teacher_invariant)
        else:
            self.data = HomographyPairs(images, crop=cfg.crop, seed=cfg.seed, base_scale=tuple(cfg.base_scale),
                                        scale_range=tuple(cfg.scale_range))
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, self._lr_factor)
        self.step_idx = 0

    def _init_from(self, weights: str) -> None:
        """Start from trained (deployed) weights. RKF layers get branch weights (1, 0, ..., 0), so
        the student starts as exactly that network and learns the rotated branches from there."""
        missing, unexpected = self.model.load_state_dict(load_model(weights).state_dict(), strict=False)
        # a branch_weight is missing whenever an RKF student loads base weights: not a new branch
        new_fine = [k for k in missing if k.startswith("fine.") and not k.endswith("branch_weight")]
        # a point descriptor head on dense-head weights starts from its own init
        new_head = [k for k in missing if k.startswith("point_head.")]
        unexpected = [k for k in unexpected if not (new_head and k.startswith("descriptor."))]
        if unexpected or any(not k.endswith("branch_weight") for k in set(missing) - set(new_fine) - set(new_head)):
            raise ValueError(f"{weights} does not fit stage {self.cfg.stage}: {missing or unexpected}")
        with torch.no_grad():
            if new_fine:  # a detector branch added to trained weights starts silent
                self.model.fine[-1].weight.zero_()
                self.model.fine[-1].bias.zero_()
            for m in self.model.modules():
                if isinstance(m, RKFConv2d) and m.branch_weight is not None:
                    m.branch_weight.zero_()
                    m.branch_weight[:, 0] = 1.0
                elif isinstance(m, RKFConv2d):
                    raise ValueError("--init needs learned fusion: sum fusion cannot represent a plain kernel")

    def _lr_factor(self, step: int) -> float:
        warm = min(1.0, (step + 1) / 100)  # short warm-up: BN statistics settle first
        return warm * 0.5 * (1 + math.cos(math.pi * min(step, self.cfg.iterations) / self.cfg.iterations))

    def _dense(self, net: torch.nn.Module, images: torch.Tensor, grid: bool = True) -> dict:
        """``net.dense(images)``; with ``amp`` the network runs in bfloat16 autocast and hands
        back float32 maps and descriptors, so the losses (InfoNCE logits, softmaxes) stay float32.
        ``grid=False``: no descriptor per cell (the point head's costs per point)."""
        kw = {"grid": grid} if isinstance(net, DRKFNet) else {}
        if not self.cfg.amp:
            return net.dense(images, **kw)

        def autocast():
            return torch.autocast(self.device.type, dtype=torch.bfloat16)

        with autocast():
            out = net.dense(images, **kw)
        full = {k: v.float() if torch.is_tensor(v) else v for k, v in out.items()}
        if "describe" in out:
            def describe(xy: torch.Tensor, fn=out["describe"]) -> torch.Tensor:
                with autocast():
                    return fn(xy).float()
            full["describe"] = describe
        return full

    def losses(self, step: int, items: list[torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """The loss terms of ``step``'s batch (``items``: that batch, made ahead by a loader)."""
        if items is None:
            items = batch(self.data, step, self.cfg.batch_size)
        items = [t.to(self.device, non_blocking=True) for t in items]
        if self.distilled == "peer":
            return self._peer_losses(*items)
        img0, img1, H, m0, m1, c0, c1 = items
        both = self._dense(self.model, torch.cat([img0, img1]))
        b = img0.shape[0]
        out0 = {k: v[:b] for k, v in both.items() if k != "describe"}
        out1 = {k: v[b:] for k, v in both.items() if k != "describe"}
        terms = {"desc": descriptor_loss(out0, out1, H, m0, m1, kind=self.cfg.desc_loss,
                                         detach_scores=self.cfg.detector == "corners")}
        rep, peak = detector_losses(out0, out1, H, m0, m1)
        terms["rep"] = self.cfg.w_rep * rep
        if self.cfg.detector == "corners":
            terms["det"] = self.cfg.w_det * 0.5 * (detector_bce(out0, c0, m0) + detector_bce(out1, c1, m1))
        elif self.cfg.detector == "r2d2":
            terms["peak"] = self.cfg.w_peak * peak
        else:
            raise ValueError(f"unknown detector loss {self.cfg.detector!r}")
        if self.cfg.w_loc > 0:
            terms["loc"] = self.cfg.w_loc * localization_loss(out0, out1, H, m0, m1)
        if self.teacher is not None:
            with torch.no_grad():
                t = self._dense(self.teacher, torch.cat([img0, img1]))
            d, s = distillation_loss(both, t, self.cfg.lambda1)
            terms["dis_desc"], terms["dis_score"] = self.cfg.lambda2 * d, self.cfg.lambda2 * s
        terms["total"] = sum(terms.values())
        return terms

    def _peer_losses(self, img0, img1, H, m0, m1, kp0, desc0, valid0, ts0, kp1, desc1, valid1, ts1,
                     turn0, turn1):
        """L_ori (InfoNCE, repeatability, localisation; detector taught the teacher's keypoints)
        + lambda2 * L_dis against the stored peer teacher (descriptors at its keypoints, local
        score softmax). With a steerer, InfoNCE compares view 0 steered by the views' relative
        step with view 1."""
        cfg = self.cfg
        # teacher keypoint slots that no view of the batch fills (padding) cost the point head
        # as much as real ones: drop them (the losses mask them out anyway)
        kp0, desc0, valid0 = _filled(kp0, desc0, valid0)
        kp1, desc1, valid1 = _filled(kp1, desc1, valid1)
        # one pass per view: each output's ``describe`` then covers exactly its own batch; only
        # view 0's cell descriptors enter a loss (view 1 is described at the correspondences)
        out0, out1 = self._dense(self.model, img0), self._dense(self.model, img1, grid=False)
        steer = None
        if self.steerer is not None and not cfg.teacher_invariant:
            steer = self._steer[(turn1 - turn0) % self.steerer.order]
        terms = {"desc": descriptor_loss(out0, out1, H, m0, m1, kind=cfg.desc_loss, detach_scores=True,
                                         steer=steer)}
        terms["rep"] = cfg.w_rep * repeatability_loss(out0, out1, H, m0, m1)  # no peakiness: the teacher sets the peaks
        hw = img0.shape[-2:]
        terms["det"] = cfg.w_det * 0.5 * (detector_bce(out0, keypoint_map(kp0, valid0, hw), m0)
                                          + detector_bce(out1, keypoint_map(kp1, valid1, hw), m1))
        if cfg.w_loc > 0:
            terms["loc"] = cfg.w_loc * localization_loss(out0, out1, H, m0, m1)
        p = cfg.teacher_points or None  # slots are strongest first: a prefix is the strongest
        terms["dis_desc"] = cfg.lambda2 * 0.5 * (
            teacher_descriptor_loss(out0, kp0[:, :p], desc0[:, :p], valid0[:, :p])
            + teacher_descriptor_loss(out1, kp1[:, :p], desc1[:, :p], valid1[:, :p]))
        terms["dis_score"] = cfg.lambda2 * cfg.lambda1 * 0.5 * (teacher_score_loss(out0, ts0, m0)
                                                                + teacher_score_loss(out1, ts1, m1))
        terms["total"] = sum(terms.values())
        return terms

    def step(self, items: list[torch.Tensor] | None = None) -> dict[str, float]:
        """One optimisation step on the batch of ``step_idx`` (``items``, if made ahead)."""
        self.model.train()
        terms = self.losses(self.step_idx, items)
        self.opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 5.0)
        self.opt.step()
        self.sched.step()
        self.step_idx += 1
        return {k: float(v.detach()) for k, v in terms.items()}

    def state(self) -> dict:
        return {"model": self.model.state_dict(), "opt": self.opt.state_dict(),
                "sched": self.sched.state_dict(), "step": self.step_idx, "config": asdict(self.cfg)}

    def load_state(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.opt.load_state_dict(state["opt"])
        self.sched.load_state_dict(state["sched"])
        self.step_idx = state["step"]


def _filled(kp: torch.Tensor, desc: torch.Tensor, valid: torch.Tensor):
    """The teacher slots (B, K, ...) that at least one image of the batch fills."""
    cols = valid.any(0)
    return kp[:, cols], desc[:, cols], valid[:, cols]


def _save_checkpoint(trainer: Trainer, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(trainer.state(), tmp)


def plot_losses(log_path: Path, png_path: Path) -> None:
    """Loss curves (smoothed) of a training log as a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    with open(log_path) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    steps = np.array([int(r["step"]) for r in rows])
    fig, ax = plt.subplots(figsize=(7, 4))
    for key in rows[0]:
        if key in ("step", "time"):
            continue
        y = np.array([float(r[key]) for r in rows])
        k = max(1, len(y) // 50)
        ys = np.convolve(y, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1:], ys, label=key)
    ax.set_xlabel("iteration"); ax.set_ylabel("loss"); ax.set_yscale("log"); ax.legend(); ax.grid(alpha=0.3)
    ax.set_title(png_path.parent.name)
    fig.tight_layout(); fig.savefig(png_path, dpi=110); plt.close(fig)


def deployed(trainer: Trainer) -> torch.nn.Module:
    """The trainer's model as it ships (RKF layers folded), on the CPU, in eval mode; its
    ``meta`` says the stage, config and step."""
    import copy

    # deploy() works on a copy already; the training model keeps its mode and layers
    model = trainer.model.deploy() if hasattr(trainer.model, "deploy") else copy.deepcopy(trainer.model)
    model.eval()
    model.meta = {"stage": trainer.cfg.stage, "iterations": trainer.cfg.iterations,
                  "step": trainer.step_idx, "config": asdict(trainer.cfg)}
    return model.cpu()


def train(cfg: TrainConfig, images=None, progress: bool = True, on_checkpoint=None) -> Path:
    """Run (or resume) one stage; writes checkpoint.pt, log.csv, losses.png, model.pt (deployed).

    ``on_checkpoint(model, step)``, if given, is called with the deployed model after every
    checkpoint (the recipes validate and ship from there, so a long run ships as it goes)."""
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    trainer = Trainer(cfg, images)
    ckpt, log = out / "checkpoint.pt", out / "log.csv"
    if ckpt.exists():
        state = torch.load(ckpt, map_location=trainer.device, weights_only=False)
        trainer.load_state(state)
        if cfg.time_limit_s > 0 and state["config"].get("time_limit_s", 0) > 0:
            cfg.iterations = state["config"]["iterations"]  # the schedule it fitted to its time
        print(f"resuming {cfg.stage} from step {trainer.step_idx}")
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    t_start = time.time()
    fields = None
    # a resumed time-limited run keeps the schedule it fitted (its checkpoint's iterations)
    calibrate = cfg.time_limit_s > 0 and trainer.step_idx == 0
    bar = tqdm(total=cfg.iterations, initial=trainer.step_idx, desc=f"train {cfg.stage}", disable=not progress)
    made = budget.batches(trainer)
    try:
        while trainer.step_idx < cfg.iterations:
            terms = trainer.step(next(made))
            bar.update(1)
            if calibrate and trainer.step_idx == budget.CALIBRATION_STEPS:
                calibrate = False
                spent = time.time() - t_start
                cfg.iterations = budget.fit_iterations(cfg, spent / budget.CALIBRATION_STEPS, trainer.step_idx,
                                                cfg.time_limit_s - spent)
                bar.total = cfg.iterations
                bar.refresh()
                tqdm.write(f"[train {cfg.stage}] {spent / budget.CALIBRATION_STEPS:.3f} s an iteration: "
                           f"{cfg.iterations} iterations fit {cfg.time_limit_s:.0f} s")
            bar.set_postfix(loss=f"{terms['total']:.3f}")
            row = {"step": trainer.step_idx, "time": round(time.time() - t_start, 2), **terms}
            if fields is None:
                fields = list(row)
                new = not log.exists() or trainer.step_idx == 1
                f = open(log, "w" if new else "a", newline="")
                writer = csv.DictWriter(f, fieldnames=fields)
                if new:
                    writer.writeheader()
            writer.writerow(row)
            if trainer.step_idx % cfg.checkpoint_every == 0 or trainer.step_idx == cfg.iterations:
                f.flush()
                _save_checkpoint(trainer, ckpt)
                plot_losses(log, out / "losses.png")
                if on_checkpoint is not None:
                    on_checkpoint(deployed(trainer), trainer.step_idx)
    finally:
        bar.close()
        if fields is not None:
            f.close()
    trainer.model.eval()
    meta = {"stage": cfg.stage, "iterations": cfg.iterations, "config": asdict(cfg),
            "device": str(trainer.device), "threads": cfg.threads,
            "train_seconds_this_run": round(time.time() - t_start, 1)}
    return save_model(deployed(trainer), out / "model.pt", meta)
