"""The DRKF models: ``rkf`` the RKF convolution and its fold into one kernel, ``network`` the
detect-and-describe network (base / RKF variants) and ``deploy()``, ``mofa`` the
multi-oriented average, ``keypoints`` dense maps to keypoints, ``weights/`` the shipped weights
and their model card; ``load_model`` / ``save_model`` here."""

from __future__ import annotations

from pathlib import Path

import torch

from ..atomic import atomic_path
from .mofa import MOFA
from .network import CELL, DRKFNet, NetConfig
from .rkf import RKFConv2d, deploy_rkf, set_explicit

WEIGHTS_DIR = Path(__file__).parent / "weights"
VARIANTS = ("base", "rkf")

__all__ = ["MOFA", "DRKFNet", "NetConfig", "RKFConv2d", "build_model", "load_model",
           "save_model", "available_weights", "deploy_rkf", "set_explicit", "CELL"]


def build_model(name: str = "base", n_rot: int = 4, weights: str | Path | None = None,
                **config) -> DRKFNet:
    """A network of variant ``name`` (``base`` or ``rkf``); random init unless ``weights``."""
    if name not in VARIANTS:
        raise ValueError(f"unknown model {name!r}; choose from {VARIANTS}")
    model = DRKFNet(NetConfig(variant=name, n_rot=n_rot, **config))
    if weights is not None:
        ckpt = torch.load(weights, map_location="cpu", weights_only=True)
        model.load_state_dict(ckpt["state_dict"] if "state_dict" in ckpt else ckpt)
    return model.eval()


def save_model(model: DRKFNet, path: str | Path, meta: dict | None = None) -> Path:
    """Write ``{config, state_dict, meta}`` as a weights file that ``load_model`` reads."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save({"config": model.cfg.to_dict(), "state_dict": model.state_dict(),
                    "meta": meta or {}}, tmp)
    return path


def available_weights() -> list[str]:
    """Names of the weights shipped inside the package."""
    return sorted(p.stem for p in WEIGHTS_DIR.glob("*.pt"))


def load_model(name: str = "drkf", device: str | torch.device = "cpu") -> DRKFNet:
    """Load shipped weights by name (``drkf``, ``base``...) or a path to a weights file."""
    path = Path(name)
    if not path.suffix:
        path = WEIGHTS_DIR / f"{name}.pt"
    if not path.exists():
        raise FileNotFoundError(
            f"no weights {name!r} (shipped: {available_weights() or 'none'}); "
            "produce them with `python pipelines/train_drkf.py`")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    cfg = dict(ckpt["config"])
    cfg["stages"] = [tuple(s) for s in cfg["stages"]]
    model = DRKFNet(NetConfig(**cfg))
    model.load_state_dict(ckpt["state_dict"])
    model.meta = ckpt.get("meta", {})
    return model.eval().to(device)
