"""The detect-and-describe network (base and RKF variants) and its deploy() re-parameterization.

Encoder: a compact VGG-like stack. Downsampling is a 2x2 stride-2 convolution, not a stride-2
3x3 one: a 2x2 kernel with stride 2 tiles the image into blocks that a 90-degree rotation maps
onto blocks, so an RKF network with sum fusion is exactly rot90-equivariant on inputs whose
sides are multiples of 8 (a strided 3x3 grid would shift by one pixel under rotation).

Heads at 1/8 resolution: a 128-D descriptor map (L2-normalised) and a detector with 8*8 logits
per cell that pixel-shuffle into a full-resolution score map (the shape the paper's local
score distillation uses). Scores are sigmoid(logits). Optionally (``fine_detector``) a small
full-resolution branch on the first block's features adds to those logits, since the 1/8
features alone must encode where inside its cell a keypoint lies (XFeat feeds raw pixels to its
keypoint head for the same reason); the shipped recipe uses it (README, "Training ablation").
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from .keypoints import extract_keypoints
from .rkf import RKFConv2d, deploy_rkf

CELL = 8


@dataclass
class NetConfig:
    """Architecture of the network. ``variant`` is ``base`` (plain convs) or ``rkf``."""

    variant: str = "base"
    n_rot: int = 4
    fusion: str = "learned"
    fusion_init: str = "asym"
    # (channels, number of 3x3 convs) per scale 1, 1/2, 1/4, 1/8
    stages: list = field(default_factory=lambda: [(8, 1), (16, 1), (32, 2), (96, 3)])
    desc_dim: int = 128
    # Full-resolution branch of the detector (see module docstring), on in the shipped recipe:
    # trained from scratch with it, base's held-out keypoint MMA@3 rose from 0.302 / 0.248
    # (upright / rotated) to 0.342 / 0.296 (README, "Training"; the current model card,
    # re-validated with the same weights, reads 0.345 / 0.294).
    fine_detector: bool = True
    # Stride of the descriptor map: 8 (one per cell) or 4, where a light top-down head adds the
    # 1/4 features to the upsampled 1/8 ones, so descriptors of keypoints a few pixels apart can
    # differ (a 1/8 map interpolated bilinearly cannot tell them apart).
    desc_stride: int = 8

    def to_dict(self) -> dict:
        return asdict(self)


def _conv(cfg: NetConfig, cin: int, cout: int, k: int, stride: int = 1) -> nn.Module:
    pad = (k - 1) // 2 if stride == 1 else 0
    if cfg.variant == "rkf":
        return RKFConv2d(cin, cout, k, stride, pad, bias=False, n_rot=cfg.n_rot,
                         fusion=cfg.fusion, fusion_init=cfg.fusion_init)
    if cfg.variant != "base":
        raise ValueError(f"unknown variant {cfg.variant!r}")
    return nn.Conv2d(cin, cout, k, stride, pad, bias=False)


class ConvBlock(nn.Module):
    def __init__(self, cfg: NetConfig, cin: int, cout: int, k: int = 3, stride: int = 1, relu: bool = True):
        super().__init__()
        self.conv = _conv(cfg, cin, cout, k, stride)
        self.bn = nn.BatchNorm2d(cout)
        self.relu = relu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.bn(self.conv(x))
        return F.relu(x, inplace=True) if self.relu else x


class DRKFNet(nn.Module):
    """Dense detector + descriptor. ``dense`` gives maps, ``extract`` gives keypoints."""

    cell = CELL

    @property
    def desc_stride(self) -> int:
        return self.cfg.desc_stride

    def __init__(self, cfg: NetConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or NetConfig()
        layers: list[nn.Module] = []
        cin = 1
        for i, (ch, n) in enumerate(cfg.stages):
            if i > 0:  # 2x2 stride-2 downsampling (see module docstring)
                layers.append(ConvBlock(cfg, cin, ch, k=2, stride=2))
                cin = ch
            for _ in range(n):
                layers.append(ConvBlock(cfg, cin, ch, k=3))
                cin = ch
        self.encoder = nn.Sequential(*layers)
        if cfg.desc_stride not in (4, 8):
            raise ValueError(f"desc_stride must be 4 or 8, not {cfg.desc_stride}")
        # index of the first layer after the 1/4 stage, where the stride-4 head taps in
        self._quarter = cfg.stages[0][1] + sum(1 + n for _, n in cfg.stages[1:3])
        # 1x1 heads: a rotated 1x1 kernel is itself, so these stay plain convolutions.
        self.descriptor = nn.Conv2d(cin, cfg.desc_dim, 1)
        if cfg.desc_stride == 4:
            self.desc_lateral = nn.Conv2d(cfg.stages[2][0], cfg.desc_dim, 1, bias=False)
            self.desc_bn = nn.BatchNorm2d(cfg.desc_dim)
            self.desc_out = nn.Conv2d(cfg.desc_dim, cfg.desc_dim, 1)
        self.detector = nn.Conv2d(cin, CELL * CELL, 1)
        if cfg.fine_detector:
            c1 = cfg.stages[0][0]
            self.fine = nn.Sequential(ConvBlock(cfg, c1, 8, 3), nn.Conv2d(8, 1, 1))

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.dense(image)

    def dense(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """Dense maps of a (B, 1, H, W) image in [0, 1].

        Returns ``descriptors`` (B, D, ceil(H/8) * 8 / s, ...) L2-normalised with s the
        descriptor stride (``cfg.desc_stride``), ``scores``
        (B, 1, H, W) in [0, 1] and their ``logits``.
        """
        if image.dim() != 4 or image.shape[1] != 1:
            raise ValueError(f"expected a (B, 1, H, W) grayscale tensor, got {tuple(image.shape)}")
        h, w = image.shape[-2:]
        if h < CELL or w < CELL:
            raise ValueError(f"image of {w}x{h} px is smaller than one {CELL}x{CELL} network cell")
        ph, pw = (-h) % CELL, (-w) % CELL
        x = F.pad(image, (0, pw, 0, ph), mode="replicate") if ph or pw else image
        full = self.encoder[0](x)  # the first block runs at full resolution
        quarter = self.encoder[1:self._quarter](full)
        feat = self.encoder[self._quarter:](quarter)
        desc = self.descriptor(feat)
        if self.cfg.desc_stride == 4:
            up = F.interpolate(desc, scale_factor=2, mode="bilinear", align_corners=False)
            desc = self.desc_out(F.relu(self.desc_bn(up + self.desc_lateral(quarter))))
        desc = F.normalize(desc, dim=1)
        logits = F.pixel_shuffle(self.detector(feat), CELL)
        if self.cfg.fine_detector:
            logits = logits + self.fine(full)
        logits = logits[..., :h, :w]
        return {"descriptors": desc, "scores": torch.sigmoid(logits), "logits": logits}

    @torch.no_grad()
    def extract(self, image: torch.Tensor, max_keypoints: int = 4096, **kwargs) -> dict[str, torch.Tensor]:
        """Keypoints of the first image of a (B, 1, H, W) batch: ``keypoints`` (N, 2) x,y px,
        ``scores`` (N), ``descriptors`` (N, D). ``kwargs`` go to ``extract_keypoints``."""
        return extract_keypoints_from(self, image, max_keypoints, **kwargs)

    def deploy(self) -> "DRKFNet":
        """A copy with every RKF layer folded into a plain conv: the base architecture."""
        model = copy.deepcopy(self)
        deploy_rkf(model)
        model.cfg = copy.deepcopy(self.cfg)
        model.cfg.variant = "base"
        return model


def extract_keypoints_from(model: nn.Module, image: torch.Tensor, max_keypoints: int = 4096,
                           **kwargs) -> dict[str, torch.Tensor]:
    """Shared ``extract`` for anything with a ``dense`` method (the network, MOFA)."""
    maps = model.dense(image)
    return extract_keypoints(maps["scores"], maps["descriptors"], max_keypoints,
                             cell=model.desc_stride, **kwargs)[0]
