"""Training losses: L_ori (description + detection) and the MOFA distillation loss L_dis.

L_ori follows D2-Net/ASLFeat: a ranking loss on the 1/8 descriptor grid whose terms are weighted
by the product of the two detection scores at each ground-truth correspondence,
``w_c = s_c s'_c / sum_q s_q s'_q``. The ranking loss is ``infonce`` (softmax cross-entropy of
each correspondence against all others in the pair; it trains from scratch) or ``triplet``
(D2-Net's hardest-in-batch margin loss; from scratch it tends to sit at the margin).

The score weighting alone does not make keypoints repeatable or well localised. Two detector
terms are available: ``corners`` (default), a per-pixel weighted binary cross-entropy towards
Shi-Tomasi corners of each view (the XFeat approach of teaching the keypoint head a reliable
detector, here a classical rotation-covariant one), and ``r2d2``, R2D2's self-supervised
repeatability (cosine similarity of the two warped score maps over local windows) and peakiness
terms. In our CPU budget r2d2 alone gave poorly repeatable keypoints (docs/results.md, "Training ablation"); the
repeatability term is kept next to the corner term so the two views agree.

``localization`` (optional, ``w_loc``): a keypoint reprojection loss in the spirit of ALIKED's.
The strongest NMS peaks of each view are refined exactly as at inference (soft-argmax of the 3x3
score window), warped by the ground-truth homography, and compared with the refined peak found
near that spot in the other view; the pixel distance (only where it is under
``LOC_MAX_PX``, i.e. the point was re-detected) trains sub-pixel agreement between the views,
which the corner targets (pixel-level) and the windowed repeatability term cannot.

L_dis (paper, "Knowledge Distillation"): mean L2 distance between student and teacher descriptor
maps plus lambda1 times the local cross-entropy between the softmaxes over the 8x8 sub-pixels of
each cell (inverse pixel shuffle of the score logits). We subtract the teacher's entropy (a
constant for the student), so the score term is a KL divergence: same gradients, zero at equality.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..models.keypoints import max_pool_stride1, refine_subpixel, simple_nms

CELL = 8
LOC_MAX_PX = 2.0  # farther than this the peak in the other view is another point: no pull


def warp_points(H: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Apply (B, 3, 3) homographies to (B, N, 2) points."""
    ones = torch.ones_like(xy[..., :1])
    p = torch.cat([xy, ones], -1) @ H.transpose(1, 2)
    return p[..., :2] / p[..., 2:].clamp(min=1e-8)


def _grid_points(h: int, w: int, device) -> torch.Tensor:
    """(h*w, 2) pixel centres of the descriptor cells."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([xs, ys], -1).reshape(-1, 2).float() * CELL + (CELL - 1) / 2


def _sample(maps: torch.Tensor, xy: torch.Tensor, size_hw) -> torch.Tensor:
    """Bilinear samples (B, C, N) of maps at pixel positions xy (B, N, 2) of an image of size_hw."""
    h, w = size_hw
    grid = torch.stack([(xy[..., 0] + 0.5) / w, (xy[..., 1] + 0.5) / h], -1) * 2 - 1
    return F.grid_sample(maps, grid[:, None], mode="bilinear", align_corners=False)[:, :, 0]


def _describe(out: dict, xy: torch.Tensor) -> torch.Tensor:
    """Unit descriptors (B, D, N) at pixel positions ``xy`` (B, N, 2): the network's own
    ``describe`` when the output has it, else bilinear samples of its 1/8 descriptor map."""
    if "describe" in out:
        return out["describe"](xy)
    d = out["descriptors"]
    return F.normalize(_sample(d, xy, (d.shape[-2] * CELL, d.shape[-1] * CELL)), dim=1)


def correspondences(H: torch.Tensor, mask0: torch.Tensor, mask1: torch.Tensor, grid_hw, image_hw):
    """Cell centres of view 0, their positions in view 1 and a validity mask."""
    b = H.shape[0]
    p0 = _grid_points(*grid_hw, H.device)[None].expand(b, -1, -1)
    p1 = warp_points(H, p0)
    h, w = image_hw
    inside = (p1[..., 0] > 4) & (p1[..., 0] < w - 5) & (p1[..., 1] > 4) & (p1[..., 1] < h - 5)
    m0 = _sample(mask0.float(), p0, image_hw)[:, 0] > 0.99
    m1 = _sample(mask1.float(), p1, image_hw)[:, 0] > 0.99
    return p0, p1, inside & m0 & m1


def descriptor_loss(out0: dict, out1: dict, H: torch.Tensor, mask0: torch.Tensor, mask1: torch.Tensor,
                    kind: str = "infonce", temperature: float = 0.05, margin: float = 1.0,
                    safe_radius: float = 12.0, score_weighting: bool = True,
                    detach_scores: bool = False, steer: torch.Tensor | None = None) -> torch.Tensor:
    """Score-weighted ranking loss over ground-truth correspondences (see module docstring).

    ``detach_scores`` keeps the weighting but stops its gradient into the detector: with an
    explicit detector target, D2-Net's weighting gradient (raise scores wherever matching is
    easy) fights that target and measurably undid it in our runs. ``steer`` (B, D, D): view 0's
    descriptors are steered by these matrices first (a steerable student: equivariance, not
    invariance, between the views).
    """
    d0 = out0["descriptors"]
    image_hw = out0["scores"].shape[-2:]
    p0, p1, valid = correspondences(H, mask0, mask1, d0.shape[-2:], image_hw)
    f0_all = d0.flatten(2)  # (B, D, N): one correspondence per 8x8 cell
    if steer is not None:
        f0_all = F.normalize(torch.bmm(steer, f0_all), dim=1)
    f1_all = _describe(out1, p1)
    s0 = F.max_pool2d(out0["scores"], CELL).flatten(2)[:, 0]  # best score in each cell
    s1 = _sample(max_pool_stride1(out1["scores"], CELL, CELL // 2)[..., :image_hw[0], :image_hw[1]],
                 p1, image_hw)[:, 0]
    losses = []
    for i in range(H.shape[0]):
        v = valid[i]
        if v.sum() < 8:
            continue
        f0, f1, q = f0_all[i][:, v].t(), f1_all[i][:, v].t(), p1[i][v]
        far = torch.cdist(q, q) > safe_radius  # negatives must not be near the true match
        sim = f0 @ f1.t()
        if kind == "infonce":
            eye = torch.eye(len(q), dtype=torch.bool, device=q.device)
            logits = (sim / temperature).masked_fill(~(far | eye), float("-inf"))
            target = torch.arange(len(q), device=q.device)
            per = 0.5 * (F.cross_entropy(logits, target, reduction="none")
                         + F.cross_entropy(logits.t(), target, reduction="none"))
        elif kind == "triplet":
            dist = torch.sqrt((2 - 2 * sim).clamp(min=1e-6))
            pos = dist.diagonal()
            big = dist.max().detach() + 10
            neg0 = torch.where(far, dist, big).min(1).values
            neg1 = torch.where(far, dist, big).min(0).values
            per = F.relu(margin + pos - torch.minimum(neg0, neg1))
        else:
            raise ValueError(f"unknown descriptor loss {kind!r}")
        if score_weighting:
            w = s0[i][v] * s1[i][v]
            if detach_scores:
                w = w.detach()
            losses.append((w / w.sum().clamp(min=1e-8) * per).sum())
        else:
            losses.append(per.mean())
    if not losses:
        return d0.sum() * 0
    return torch.stack(losses).mean()


def repeatability_loss(out0: dict, out1: dict, H: torch.Tensor, mask0: torch.Tensor, mask1: torch.Tensor,
                       window: int = 16) -> torch.Tensor:
    """R2D2 repeatability: 1 - cosine similarity of the two full-resolution score maps, patch by patch."""
    s0, s1 = out0["scores"], out1["scores"]
    b, _, h, w = s0.shape
    ys, xs = torch.meshgrid(torch.arange(h, device=s0.device), torch.arange(w, device=s0.device), indexing="ij")
    p0 = torch.stack([xs, ys], -1).reshape(1, -1, 2).float().expand(b, -1, -1)
    p1 = warp_points(H, p0)
    s1w = _sample(s1, p1, (h, w)).reshape(b, 1, h, w)
    v1 = _sample(mask1.float(), p1, (h, w)).reshape(b, 1, h, w)
    valid = (mask0.float() * (v1 > 0.99).float())
    a, c = s0 * valid, s1w * valid
    num = F.avg_pool2d(a * c, window)
    den = torch.sqrt((F.avg_pool2d(a * a, window) * F.avg_pool2d(c * c, window)).clamp(min=1e-12))
    cover = F.avg_pool2d(valid, window) > 0.5
    cos = (num / den)[cover]
    return 1 - cos.mean() if cos.numel() else s0.sum() * 0


def peakiness_loss(out0: dict, out1: dict, window: int = 16) -> torch.Tensor:
    """R2D2 peakiness: 1 - (local max - local mean) of each score map, averaged over both views."""
    peak = 0
    for s in (out0["scores"], out1["scores"]):
        peak = peak + 1 - (F.max_pool2d(s, window + 1, 1, window // 2) - F.avg_pool2d(s, window + 1, 1, window // 2)).mean()
    return peak / 2


def detector_losses(out0: dict, out1: dict, H: torch.Tensor, mask0: torch.Tensor, mask1: torch.Tensor,
                    window: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    """R2D2 repeatability and peakiness losses on the full-resolution score maps."""
    return repeatability_loss(out0, out1, H, mask0, mask1, window), peakiness_loss(out0, out1, window)


def _peak_near(scores: torch.Tensor, xy: torch.Tensor, radius: int = 2) -> torch.Tensor:
    """Integer position (N, 2) of the highest score within ``radius`` of each point of a (H, W) map."""
    h, w = scores.shape
    offsets = torch.arange(-radius, radius + 1, device=xy.device)
    dy, dx = torch.meshgrid(offsets, offsets, indexing="ij")
    cx, cy = xy[:, 0:1].round().long(), xy[:, 1:2].round().long()
    xs = (cx + dx.reshape(1, -1)).clamp(0, w - 1)
    ys = (cy + dy.reshape(1, -1)).clamp(0, h - 1)
    best = scores[ys, xs].argmax(1, keepdim=True)
    return torch.cat([xs.gather(1, best), ys.gather(1, best)], 1).to(xy.dtype)


def localization_loss(out0: dict, out1: dict, H: torch.Tensor, mask0: torch.Tensor,
                      mask1: torch.Tensor, num_keypoints: int = 256, border: int = 4) -> torch.Tensor:
    """Mean distance (px) between warped refined keypoints and the refined peaks they land on.

    Both directions (0 -> 1 with H, 1 -> 0 with its inverse); see the module docstring.
    """
    Hinv = torch.linalg.inv(H)
    losses = []
    for src, dst, Hs, mdst in ((out0, out1, H, mask1), (out1, out0, Hinv, mask0)):
        s_src, s_dst = src["scores"][:, 0], dst["scores"][:, 0]
        b, h, w = s_src.shape
        nms = simple_nms(s_src.detach()[:, None], 2)[:, 0]
        nms[:, :border], nms[:, h - border:], nms[:, :, :border], nms[:, :, w - border:] = 0, 0, 0, 0
        is_peak = simple_nms(s_dst.detach()[:, None], 2)[:, 0] > 0
        for i in range(b):
            vals, idx = nms[i].reshape(-1).topk(min(num_keypoints, h * w))
            idx = idx[vals > 0]
            if len(idx) == 0:
                continue
            xy = torch.stack([idx % w, idx // w], 1).to(s_src.dtype)
            p = refine_subpixel(s_src[i], xy)
            q = warp_points(Hs[i:i + 1], p[None])[0]
            inside = ((q[:, 0] > border) & (q[:, 0] < w - 1 - border)
                      & (q[:, 1] > border) & (q[:, 1] < h - 1 - border))
            if inside.sum() == 0:
                continue
            q = q[inside]
            qi = q.detach().round().long()
            keep = mdst[i, 0][qi[:, 1], qi[:, 0]] > 0.5
            q = q[keep]
            if len(q) == 0:
                continue
            peak = _peak_near(s_dst[i].detach(), q.detach())
            # the window's maximum must be a peak of its own, not the flank of a farther one
            on_peak = is_peak[i][peak[:, 1].long(), peak[:, 0].long()]
            q, peak = q[on_peak], peak[on_peak]
            if len(q) == 0:
                continue
            r = refine_subpixel(s_dst[i], peak)
            dist = (q - r).norm(dim=1)
            repeated = dist.detach() < LOC_MAX_PX
            if repeated.any():
                losses.append(dist[repeated].mean())
    if not losses:
        return out0["scores"].sum() * 0
    return torch.stack(losses).mean()


def detector_bce(out: dict, target: torch.Tensor, mask: torch.Tensor, pos_weight: float = 20.0) -> torch.Tensor:
    """Weighted BCE of the full-resolution score logits towards a corner map (B, 1, H, W)."""
    w = torch.where(target > 0.5, torch.full_like(target, pos_weight), torch.ones_like(target))
    loss = F.binary_cross_entropy_with_logits(out["logits"], target, weight=w * mask.float(), reduction="sum")
    return loss / (w * mask.float()).sum().clamp(min=1)


def distillation_loss(student: dict, teacher: dict, lambda1: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(descriptor term, score term) of L_dis; L_dis = desc + lambda1 * score."""
    desc = (student["descriptors"] - teacher["descriptors"]).norm(dim=1).mean()
    ls, lt = student["logits"], teacher["logits"]
    h, w = ls.shape[-2:]
    ph, pw = (-h) % CELL, (-w) % CELL
    if ph or pw:
        ls, lt = F.pad(ls, (0, pw, 0, ph)), F.pad(lt, (0, pw, 0, ph))
    log_ps = F.log_softmax(F.pixel_unshuffle(ls, CELL), dim=1)
    log_pt = F.log_softmax(F.pixel_unshuffle(lt, CELL), dim=1)
    # Cross-entropy minus the teacher's entropy (= KL): same gradient, and zero when equal.
    score = (log_pt.exp() * (log_pt - log_ps)).sum(1).mean()
    return desc, lambda1 * score


def teacher_descriptor_loss(out: dict, kp: torch.Tensor, desc: torch.Tensor,
                            valid: torch.Tensor) -> torch.Tensor:
    """L_dis (descriptors) against a sparse teacher: mean L2 distance between the student's
    descriptors at the teacher keypoints ``kp`` (B, K, 2) and their teacher descriptors
    ``desc`` (B, K, D), over ``valid`` (B, K)."""
    f = _describe(out, kp).transpose(1, 2)  # (B, K, D)
    dist = (f - desc).norm(dim=-1)
    return (dist * valid).sum() / valid.sum().clamp(min=1)


def teacher_score_loss(out: dict, teacher_scores: torch.Tensor, mask: torch.Tensor,
                       eps: float = 1e-4) -> torch.Tensor:
    """L_dis (scores): KL of the softmax over the 8x8 pixels of each cell, student logits
    against the teacher's (the logit of its warped score map), on cells inside ``mask``."""
    ls = out["logits"]
    lt = torch.logit(teacher_scores.clamp(eps, 1 - eps))
    log_ps = F.log_softmax(F.pixel_unshuffle(ls, CELL), dim=1)
    log_pt = F.log_softmax(F.pixel_unshuffle(lt, CELL), dim=1)
    inside = F.avg_pool2d(mask.float(), CELL)[:, 0] > 0.999
    kl = (log_pt.exp() * (log_pt - log_ps)).sum(1)
    return (kl * inside).sum() / inside.sum().clamp(min=1)


def keypoint_map(kp: torch.Tensor, valid: torch.Tensor, hw) -> torch.Tensor:
    """(B, 1, H, W) map with 1 at the rounded ``valid`` keypoints ``kp`` (B, K, 2)."""
    b = kp.shape[0]
    h, w = hw
    target = torch.zeros(b, h * w, device=kp.device)
    xy = kp.round().long()
    xy[..., 0].clamp_(0, w - 1)
    xy[..., 1].clamp_(0, h - 1)
    idx = xy[..., 1] * w + xy[..., 0]
    target.scatter_reduce_(1, idx, valid.float(), reduce="amax")
    return target.reshape(b, 1, h, w)
