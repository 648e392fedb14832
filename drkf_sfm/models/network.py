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
keypoint head for the same reason); the shipped recipe uses it (docs/results.md, "Training ablation").
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.nn.utils.fusion import fuse_conv_bn_eval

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
    # (upright / rotated) to 0.342 / 0.296 (docs/results.md, "Training ablation"; the current model card,
    # re-validated with the same weights, reads 0.345 / 0.294).
    fine_detector: bool = True
    # ``dense``: a 1x1 head on the 1/8 features, sampled bilinearly at keypoints (the first
    # weights). ``point``: the descriptor of a point is an MLP of the features of every scale
    # sampled around it (a 3x3 pattern at 1/1, 1/2 and 1/4, the point at 1/8), so keypoints a
    # few pixels apart get different descriptors, as the sparse heads of ALIKED or DISK give;
    # it costs per keypoint, not per pixel.
    desc_head: str = "dense"
    # hidden width of the point head's MLP: capacity that costs per keypoint, not per pixel
    point_hidden: int = 256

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

    def fold_batchnorm(self) -> None:
        """Fold the (eval-mode) batch norm into the convolution: the same outputs, one pass fewer."""
        if isinstance(self.bn, nn.BatchNorm2d):
            self.conv, self.bn = fuse_conv_bn_eval(self.conv.eval(), self.bn.eval()), nn.Identity()


class DRKFNet(nn.Module):
    """Dense detector + descriptor. ``dense`` gives maps, ``extract`` gives keypoints."""

    cell = CELL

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
        if cfg.desc_head not in ("dense", "point"):
            raise ValueError(f"desc_head must be 'dense' or 'point', not {cfg.desc_head!r}")
        # where each scale ends in the encoder (the point head taps all four)
        ends, i = [], 0
        for k, (_, n) in enumerate(cfg.stages):
            i += n + (k > 0)
            ends.append(i)
        self._ends = ends
        # 1x1 heads: a rotated 1x1 kernel is itself, so these stay plain convolutions.
        if cfg.desc_head == "dense":
            self.descriptor = nn.Conv2d(cin, cfg.desc_dim, 1)
        else:
            self.point_head = PointHead([c for c, _ in cfg.stages], cfg.desc_dim, cfg.point_hidden)
        self.detector = nn.Conv2d(cin, CELL * CELL, 1)
        if cfg.fine_detector:
            c1 = cfg.stages[0][0]
            self.fine = nn.Sequential(ConvBlock(cfg, c1, 8, 3), nn.Conv2d(8, 1, 1))

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.dense(image)

    def dense(self, image: torch.Tensor, grid: bool = True) -> dict[str, torch.Tensor]:
        """Dense maps of a (B, 1, H, W) image in [0, 1].

        Returns ``descriptors`` (B, D, ceil(H/8), ceil(W/8)) L2-normalised, one per 8x8 cell
        (``grid=False`` skips them), ``scores`` (B, 1, H, W) in [0, 1], their ``logits``, and
        ``describe``: (B, N, 2) pixel positions -> (B, D, N) unit descriptors at those points
        (bilinear samples of the map for the dense head, the point head's own for ``point``).
        """
        if image.dim() != 4 or image.shape[1] != 1:
            raise ValueError(f"expected a (B, 1, H, W) grayscale tensor, got {tuple(image.shape)}")
        h, w = image.shape[-2:]
        if h < CELL or w < CELL:
            raise ValueError(f"image of {w}x{h} px is smaller than one {CELL}x{CELL} network cell")
        ph, pw = (-h) % CELL, (-w) % CELL
        x = F.pad(image, (0, pw, 0, ph), mode="replicate") if ph or pw else image
        levels, y = [], x
        for start, end in zip([0, *self._ends[:-1]], self._ends):
            y = self.encoder[start:end](y)
            levels.append(y)
        full, feat = levels[0], levels[-1]  # 1/1 (the first block) and 1/8 features
        extent = x.shape[-2:]
        out: dict = {}
        if self.cfg.desc_head == "dense":
            dmap = F.normalize(self.descriptor(feat), dim=1)
            out["describe"] = lambda xy: F.normalize(sample_maps(dmap, xy, extent), dim=1)
            out["descriptors"] = dmap
        else:
            out["describe"] = lambda xy: self.point_head(levels, xy, extent)
            if grid:
                b, _, hc, wc = feat.shape
                centres = cell_centres(hc, wc, feat.device)[None].expand(b, -1, -1)
                out["descriptors"] = out["describe"](centres).reshape(b, -1, hc, wc)
        logits = F.pixel_shuffle(self.detector(feat), CELL)
        if self.cfg.fine_detector:
            logits = logits + self.fine(full)
        logits = logits[..., :h, :w]
        out.update(scores=torch.sigmoid(logits), logits=logits)
        return out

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

    def for_inference(self) -> "DRKFNet":
        """A copy for extraction only, with the same outputs (to float rounding) in about half
        the CPU time: RKF folded (``deploy``), every batch norm folded into its convolution, and
        the convolutions' weights channels-last, oneDNN's fast layout. The two go together: with
        a batch norm between two convolutions, the layout changes cost what the layout gains.
        """
        model = self.deploy() if self.cfg.variant != "base" else copy.deepcopy(self)
        for m in model.modules():
            if isinstance(m, ConvBlock):
                m.fold_batchnorm()
        return model.to(memory_format=torch.channels_last).eval()


def extract_keypoints_from(model: nn.Module, image: torch.Tensor, max_keypoints: int = 4096,
                           **kwargs) -> dict[str, torch.Tensor]:
    """Shared ``extract`` for anything with a ``dense`` method (the network, MOFA)."""
    maps = model.dense(image, grid=False) if isinstance(model, DRKFNet) else model.dense(image)
    describe = maps.get("describe")
    descriptors = maps.get("descriptors")
    if describe is not None:  # descriptors at the keypoints themselves
        descriptors = lambda i, xy: describe(xy[None])[0].t()  # noqa: E731 (only image 0 is kept)
    return extract_keypoints(maps["scores"], descriptors, max_keypoints, cell=CELL, **kwargs)[0]


def cell_centres(h: int, w: int, device=None) -> torch.Tensor:
    """(h*w, 2) pixel centres x, y of the 8x8 cells of a (h, w) cell grid, row-major."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([xs, ys], -1).reshape(-1, 2).float() * CELL + (CELL - 1) / 2


def sample_maps(maps: torch.Tensor, xy: torch.Tensor, extent) -> torch.Tensor:
    """Bilinear samples (B, C, N) of (B, C, h, w) maps covering an image of ``extent`` (H, W)
    pixels at pixel positions ``xy`` (B, N, 2) (top-left pixel centre = 0, 0)."""
    hh, ww = extent
    grid = torch.stack([(xy[..., 0] + 0.5) / ww, (xy[..., 1] + 0.5) / hh], -1) * 2 - 1
    return F.grid_sample(maps, grid[:, None].to(maps.dtype), mode="bilinear", padding_mode="border",
                         align_corners=False)[:, :, 0]


class PointHead(nn.Module):
    """Descriptor of a point from the features of every scale sampled around it (see NetConfig)."""

    SPACING = (2, 4, 8, None)  # pixels between the 3x3 samples at 1/1, 1/2, 1/4; 1/8: the point

    def __init__(self, channels: list[int], dim: int, hidden: int = 256):
        super().__init__()
        offsets = []
        for s in self.SPACING:
            if s is None:
                offsets.append(torch.zeros(1, 2))
            else:
                g = torch.tensor([-s, 0.0, s])
                offsets.append(torch.stack(torch.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2))
        for i, o in enumerate(offsets):
            self.register_buffer(f"offsets{i}", o, persistent=False)
        cin = sum(c * len(o) for c, o in zip(channels, offsets))
        self.mlp = nn.Sequential(nn.Conv1d(cin, hidden, 1), nn.ReLU(inplace=True), nn.Conv1d(hidden, dim, 1))

    def forward(self, levels: list[torch.Tensor], xy: torch.Tensor, extent) -> torch.Tensor:
        b, n = xy.shape[:2]
        parts = []
        for i, fmap in enumerate(levels):
            off = getattr(self, f"offsets{i}")
            pts = (xy[:, :, None, :] + off).reshape(b, -1, 2)
            # (B, N, C * K), channel c's K samples at c * K + k
            parts.append(sample_maps(fmap, pts, extent).reshape(b, fmap.shape[1], n, -1)
                         .permute(0, 2, 1, 3).reshape(b, n, -1))
        # the 1x1 Conv1d layers applied as matrix products over the points: the same weights,
        # about a fifth faster to train than a Conv1d on a CPU
        first, last = self.mlp[0], self.mlp[2]
        h = F.relu(F.linear(torch.cat(parts, -1), first.weight[..., 0], first.bias))
        return F.normalize(F.linear(h, last.weight[..., 0], last.bias), dim=-1).transpose(1, 2)
