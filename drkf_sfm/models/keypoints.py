"""From dense maps to keypoints: NMS, border removal, top-k, sub-pixel refinement, sampling."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def max_pool_stride1(x: torch.Tensor, kernel: int, padding: int) -> torch.Tensor:
    """``F.max_pool2d(x, kernel, 1, padding)``, exactly. A square window's max is separable;
    each 1-D pass, without a gradient, is the maximum of ``kernel`` shifted views of the padded
    map: element-wise passes that cost about a tenth of the pooling operator on a full-resolution
    map on a CPU (its index bookkeeping). With a gradient it stays the pooling operator, whose
    backward sends a tie to one element as training always had it."""
    if x.requires_grad and torch.is_grad_enabled():
        x = F.max_pool2d(x, (1, kernel), stride=1, padding=(0, padding))
        return F.max_pool2d(x, (kernel, 1), stride=1, padding=(padding, 0))
    for dim in (-1, -2):
        pad = (padding, padding, 0, 0) if dim == -1 else (0, 0, padding, padding)
        padded = F.pad(x, pad, value=float("-inf"))
        n = padded.shape[dim] - kernel + 1
        out = padded.narrow(dim, 0, n)
        for shift in range(1, kernel):
            out = torch.maximum(out, padded.narrow(dim, shift, n))
        x = out
    return x


def simple_nms(scores: torch.Tensor, radius: int) -> torch.Tensor:
    """Keep local maxima of ``scores`` (B, 1, H, W) in a (2r+1)^2 window; others set to 0."""
    if radius <= 0:
        return scores
    pooled = max_pool_stride1(scores, 2 * radius + 1, radius)
    return torch.where(scores == pooled, scores, torch.zeros_like(scores))


def refine_subpixel(scores: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Soft-argmax of the 3x3 score window around integer keypoints ``xy`` (N, 2) of a (H, W) map."""
    h, w = scores.shape
    offsets = torch.tensor([-1, 0, 1], device=xy.device)
    dy, dx = torch.meshgrid(offsets, offsets, indexing="ij")
    xs = (xy[:, 0:1].long() + dx.reshape(1, -1)).clamp(0, w - 1)
    ys = (xy[:, 1:2].long() + dy.reshape(1, -1)).clamp(0, h - 1)
    patch = scores[ys, xs]  # (N, 9)
    weights = torch.softmax(patch / 0.1, dim=1)  # temperature on [0,1] scores: peaky but smooth
    delta = torch.stack([(weights * dx.reshape(1, -1)).sum(1), (weights * dy.reshape(1, -1)).sum(1)], 1)
    return xy + delta.clamp(-0.5, 0.5)


def refine_quadratic(scores: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """The peak of a parabola through the score and its two neighbours, per axis (SIFT's
    second-order fit, separable), around integer keypoints ``xy`` (N, 2) of a (H, W) map;
    offsets clamped to half a pixel (a flat or saddle neighbourhood stays put)."""
    h, w = scores.shape
    x, y = xy[:, 0].long().clamp(1, w - 2), xy[:, 1].long().clamp(1, h - 2)
    c = scores[y, x]

    def offset(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        curvature = lo - 2 * c + hi
        safe = torch.where(curvature < 0, curvature, -torch.ones_like(curvature))
        return torch.where(curvature < 0, 0.5 * (lo - hi) / safe, torch.zeros_like(c)).clamp(-0.5, 0.5)

    delta = torch.stack([offset(scores[y, x - 1], scores[y, x + 1]),
                         offset(scores[y - 1, x], scores[y + 1, x])], 1)
    return xy + delta


SUBPIXEL = {True: refine_subpixel, "softmax": refine_subpixel, "quadratic": refine_quadratic}


def sample_descriptors(descriptors: torch.Tensor, xy: torch.Tensor, cell: int) -> torch.Tensor:
    """Bilinearly sample a (D, h, w) descriptor map at pixel positions ``xy`` (N, 2); (N, D), L2-normed.

    Descriptor cell (i, j) describes pixel centre (cell*j + (cell-1)/2, cell*i + (cell-1)/2).
    """
    d, h, w = descriptors.shape
    grid = torch.stack([(xy[:, 0] + 0.5) / (cell * w), (xy[:, 1] + 0.5) / (cell * h)], -1) * 2 - 1
    out = F.grid_sample(descriptors[None], grid[None, None].to(descriptors.dtype), mode="bilinear",
                        padding_mode="border", align_corners=False)
    return F.normalize(out[0, :, 0].t(), dim=1)


def extract_keypoints(
    scores: torch.Tensor,
    descriptors,
    max_keypoints: int = 4096,
    nms_radius: int = 2,
    border: int = 4,
    threshold: float = 0.0,
    cell: int = 8,
    subpixel: bool | str = True,
) -> list[dict[str, torch.Tensor]]:
    """Keypoints from dense maps, one dict per batch element.

    ``nms_radius`` 2 (a 5x5 window, as ALIKED and DISK use) was chosen on held-out training
    pairs: keypoint MMA@3 px 0.35 against 0.19 with SuperPoint's radius 4 (docs/results.md, "Design measurements").

    Args:
        scores: (B, 1, H, W) detection scores in [0, 1].
        descriptors: (B, D, ceil(H/cell), ceil(W/cell)) dense descriptors, or a function
            ``(batch index, xy (N, 2)) -> (N, D)`` that describes the points themselves.
        subpixel: ``True`` / ``"softmax"`` (a soft-argmax of the 3x3 scores), ``"quadratic"``
            (``refine_quadratic``) or ``False`` (integer pixels).
    Returns:
        ``keypoints`` (N, 2) x, y in input pixels (top-left pixel centre = 0, 0), ``scores`` (N),
        ``descriptors`` (N, D), sorted by decreasing score.
    """
    b, _, h, w = scores.shape
    nms = simple_nms(scores, nms_radius)
    if border > 0:
        mask = torch.zeros_like(nms, dtype=torch.bool)
        mask[..., border:h - border, border:w - border] = True
        nms = torch.where(mask, nms, torch.zeros_like(nms))
    out = []
    for i in range(b):
        flat = nms[i, 0].reshape(-1)
        k = min(max_keypoints, flat.numel()) if max_keypoints > 0 else flat.numel()
        vals, idx = torch.topk(flat, k)
        keep = vals > threshold
        vals, idx = vals[keep], idx[keep]
        xy = torch.stack([idx % w, idx // w], 1).to(scores.dtype)
        if subpixel and len(xy):
            if subpixel not in SUBPIXEL:
                raise ValueError(f"subpixel must be one of {list(SUBPIXEL)} or False, not {subpixel!r}")
            xy = SUBPIXEL[subpixel](scores[i, 0], xy)
        if callable(descriptors):
            desc = descriptors(i, xy) if len(xy) else None
            if desc is None:
                desc = scores.new_zeros((0, 0))
        else:
            desc = sample_descriptors(descriptors[i], xy, cell) if len(xy) else \
                descriptors.new_zeros((0, descriptors.shape[1]))
        out.append({"keypoints": xy, "scores": vals, "descriptors": desc})
    return out


def rot90_points(xy: torch.Tensor, k: int, width: int, height: int) -> torch.Tensor:
    """Where pixel centres ``xy`` (N, 2) of a (height, width) image land after
    ``torch.rot90(image, k, dims=(-2, -1))`` (counter-clockwise quarter turns)."""
    x, y, w = xy[:, 0], xy[:, 1], width
    for i in range(k % 4):
        x, y = y, (w - 1) - x
        w = height if i % 2 == 0 else width
    return torch.stack([x, y], 1)
