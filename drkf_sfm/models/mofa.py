"""Multi-oriented Feature Aggregation (MOFA): average of de-rotated outputs of N rotated inputs.

``MOFA(I) = 1/N sum_n rot_{-theta_n}(F(rot_{theta_n}(I)))``. For N = 4 the rotations are exact
(``torch.rot90`` on an image padded to a multiple of 8, so the 1/8 descriptor grid maps onto
itself) and MOFA is exactly rot90-equivariant whatever the model. For other N the image is
rotated on the same canvas by bilinear resampling; pixels that leave the canvas are missing from
that branch, and the average is taken over the branches that saw each pixel.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .network import CELL, extract_keypoints_from


def _rotate(x: torch.Tensor, theta: float) -> torch.Tensor:
    """Rotate (B, C, H, W) maps counter-clockwise (as torch.rot90 dims=(-2,-1)) about the centre."""
    c, s = math.cos(theta), math.sin(theta)
    affine = torch.tensor([[c, s, 0.0], [-s, c, 0.0]], dtype=x.dtype, device=x.device)
    h, w = x.shape[-2:]
    affine[0, 1] *= h / w  # normalised coords differ per axis on non-square canvases
    affine[1, 0] *= w / h
    grid = F.affine_grid(affine[None].expand(x.shape[0], 2, 3), list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class MOFA(nn.Module):
    """Wrap ``model`` (with a ``dense`` method) into its multi-oriented average."""

    cell = CELL

    def __init__(self, model: nn.Module, n_rot: int = 4):
        super().__init__()
        self.model, self.n_rot = model, n_rot


    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.dense(image)

    def dense(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """Same contract as ``DRKFNet.dense`` (descriptors on the cell grid only)."""
        h, w = image.shape[-2:]
        if h < CELL or w < CELL:
            raise ValueError(f"image of {w}x{h} px is smaller than one {CELL}x{CELL} network cell")
        ph, pw = (-h) % CELL, (-w) % CELL
        x = F.pad(image, (0, pw, 0, ph), mode="replicate") if ph or pw else image
        if self.n_rot == 4:
            desc, logits, scores = self._exact(x)
        else:
            desc, logits, scores = self._resampled(x)
        return {"descriptors": F.normalize(desc, dim=1), "scores": scores[..., :h, :w],
                "logits": logits[..., :h, :w]}

    def _exact(self, x):
        desc = logits = scores = 0
        for k in range(4):
            out = self.model.dense(torch.rot90(x, k, dims=(-2, -1)))
            desc = desc + torch.rot90(out["descriptors"], -k, dims=(-2, -1))
            logits = logits + torch.rot90(out["logits"], -k, dims=(-2, -1))
            scores = scores + torch.rot90(out["scores"], -k, dims=(-2, -1))
        return desc / 4, logits / 4, scores / 4

    def _resampled(self, x):
        desc = logits = scores = 0
        wd = ws = 0
        ones = torch.ones_like(x[:, :1])
        for n in range(self.n_rot):
            t = 2 * math.pi * n / self.n_rot
            out = self.model.dense(_rotate(x, t))
            valid = (_rotate(_rotate(ones, t), -t) > 0.99).to(x.dtype)
            valid_d = F.avg_pool2d(valid, CELL) > 0.99
            desc = desc + _rotate(out["descriptors"], -t) * valid_d
            logits = logits + _rotate(out["logits"], -t) * valid
            scores = scores + _rotate(out["scores"], -t) * valid
            wd, ws = wd + valid_d, ws + valid
        return desc / wd.clamp(min=1), logits / ws.clamp(min=1), scores / ws.clamp(min=1)

    @torch.no_grad()
    def extract(self, image: torch.Tensor, max_keypoints: int = 4096, **kwargs) -> dict[str, torch.Tensor]:
        return extract_keypoints_from(self, image, max_keypoints, **kwargs)

    def deploy(self) -> "MOFA":
        return MOFA(self.model.deploy() if hasattr(self.model, "deploy") else self.model, self.n_rot)
