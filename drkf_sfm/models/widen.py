"""Widen a trained network without changing what it computes (the capacity experiment of DRKF v3).

``widen(model, 2)`` gives a copy of a deployed network with twice the channels at every scale
whose outputs are exactly the narrow network's: each old channel keeps its weights, each new
one starts from the usual random init, and every weight from a new channel into an old one (or
into a head) is zero. So the new channels compute but feed nothing yet; the heads' weights on
them get a gradient at the first step, and training grows into them from the narrow network's
function instead of from scratch. Duplicating channels (Net2Net's wider operator) would also
be exact, but the copies would get the same update under Adam and stay copies.

``widen_point_head(model, 512)`` does the same to the point descriptor head's hidden layer
alone: capacity that costs per keypoint at inference, not per pixel.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from .network import DRKFNet


def widen(model: DRKFNet, factor: int = 2, seed: int = 0) -> DRKFNet:
    """A ``factor``-times wider copy of the deployed (``base``) ``model`` with the same outputs."""
    if model.cfg.variant != "base":
        raise ValueError("widen a deployed network (model.deploy()), not an RKF one")
    if factor < 1:
        raise ValueError(f"factor must be >= 1, got {factor}")
    torch.manual_seed(seed)
    wide = DRKFNet(replace(model.cfg, stages=[(c * factor, n) for c, n in model.cfg.stages]))
    wide = wide.to(next(model.parameters()).device)
    # state_dict() tensors share the parameters' storage: writing them sets the wide network
    narrow, target = model.state_dict(), wide.state_dict()
    with torch.no_grad():
        for name, w in target.items():
            old = narrow[name]
            if name == "point_head.mlp.0.weight":
                _widen_point_input(w, old, model, wide)
            elif w.dim() == 0 or w.shape == old.shape:
                w.copy_(old)
            elif w.dim() == 1:  # batch norm of a widened convolution: old channels first
                w[: old.shape[0]].copy_(old)
            else:  # (C_out, C_in, ...): old outputs read only old inputs
                co, ci = old.shape[:2]
                w[:co, ci:].zero_()
                w[:co, :ci].copy_(old)
    wide.meta = dict(getattr(model, "meta", {}), widened_from=[list(s) for s in model.cfg.stages])
    return wide.eval()


def _widen_point_input(w: torch.Tensor, old: torch.Tensor, model: DRKFNet, wide: DRKFNet) -> None:
    """The point head's first layer reads, per scale, channel c's samples at ``c * K + k``
    (``PointHead.forward``): map each scale's block to its place in the wider input."""
    head = model.point_head
    w.zero_()
    src = dst = 0
    for i, ((c_old, _), (c_new, _)) in enumerate(zip(model.cfg.stages, wide.cfg.stages)):
        k = getattr(head, f"offsets{i}").shape[0]
        w[:, dst: dst + c_old * k].copy_(old[:, src: src + c_old * k])
        src, dst = src + c_old * k, dst + c_new * k


def widen_point_head(model: DRKFNet, hidden: int, seed: int = 0) -> DRKFNet:
    """A copy of the deployed ``model`` whose point head has ``hidden`` hidden units, with the
    same outputs: the new units read the features from a random init and feed the descriptor
    through zero weights."""
    if model.cfg.variant != "base" or model.cfg.desc_head != "point":
        raise ValueError("widen_point_head takes a deployed network with the point descriptor head")
    old = model.cfg.point_hidden
    if hidden < old:
        raise ValueError(f"hidden must be >= the head's {old}, got {hidden}")
    torch.manual_seed(seed)
    wide = DRKFNet(replace(model.cfg, point_hidden=hidden)).to(next(model.parameters()).device)
    narrow, target = model.state_dict(), wide.state_dict()
    with torch.no_grad():
        for name, w in target.items():
            src = narrow[name]
            if w.shape == src.shape:
                w.copy_(src)
            elif name in ("point_head.mlp.0.weight", "point_head.mlp.0.bias"):
                w[:old].copy_(src)  # the new rows keep their random init
            elif name == "point_head.mlp.2.weight":  # (dim, hidden, 1): new units feed nothing yet
                w[:, old:].zero_()
                w[:, :old].copy_(src)
            else:
                raise ValueError(f"{name}: unexpected shape {tuple(w.shape)} against {tuple(src.shape)}")
    wide.meta = dict(getattr(model, "meta", {}), point_hidden_from=old)
    return wide.eval()
