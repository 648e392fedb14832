"""Matching guided by a pair's predicted geometry: ``footprint_overlap`` says whether two photos
can see the same ground at all (from GPS and height), ``guided_match`` matches keypoints only
where a predicted homography says they can correspond."""

from __future__ import annotations

import math

import numpy as np
import torch


def footprint_radius(height_m: float, focal_px: float, short_side_px: float) -> float:
    """Ground radius (m) of the circle inscribed in a nadir photo's footprint.

    The half field of view of the SHORTER image side gives a circle that lies inside the seen
    rectangle whatever the camera's heading, so overlap computed from it is a lower bound.
    """
    if not (height_m >= 0 and focal_px > 0 and short_side_px > 0):
        raise ValueError(f"need height_m >= 0, focal_px > 0, short_side_px > 0; got "
                         f"{height_m}, {focal_px}, {short_side_px}")
    return float(height_m) * (0.5 * float(short_side_px) / float(focal_px))


def footprint_overlap(center_a, center_b, radius_a: float, radius_b: float) -> float:
    """Intersection area of two ground circles over the area of the smaller one (0..1).

    Centres are (east, north) in metres. Uses the exact circle-circle lens area.
    """
    ca = np.asarray(center_a, dtype=np.float64).reshape(-1)
    cb = np.asarray(center_b, dtype=np.float64).reshape(-1)
    if ca.shape != (2,) or cb.shape != (2,):
        raise ValueError(f"centres must be (east, north) pairs, got shapes {ca.shape}, {cb.shape}")
    r1, r2 = float(radius_a), float(radius_b)
    if not (r1 > 0 and r2 > 0 and math.isfinite(r1) and math.isfinite(r2)):
        raise ValueError(f"radii must be positive and finite, got {radius_a}, {radius_b}")
    d = float(np.hypot(*(ca - cb)))
    if not math.isfinite(d):
        raise ValueError("centres must be finite")
    rmin = min(r1, r2)
    if d >= r1 + r2:
        return 0.0
    if d <= abs(r1 - r2):
        return 1.0  # the smaller circle lies inside the larger one
    # the two circular segments on either side of the common chord, minus the kite between them
    c1 = np.clip((d * d + r1 * r1 - r2 * r2) / (2 * d * r1), -1.0, 1.0)
    c2 = np.clip((d * d + r2 * r2 - r1 * r1) / (2 * d * r2), -1.0, 1.0)
    kite = (-d + r1 + r2) * (d + r1 - r2) * (d - r1 + r2) * (d + r1 + r2)
    area = r1 * r1 * math.acos(c1) + r2 * r2 * math.acos(c2) - 0.5 * math.sqrt(max(kite, 0.0))
    return float(min(max(area / (math.pi * rmin * rmin), 0.0), 1.0))


def _project(H: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply H to (N, 2) points in float64; returns the points and a mask of w > 0."""
    w = pts @ H[2, :2] + H[2, 2]
    xy = pts @ H[:2, :2].T + H[:2, 2]
    front = w > 0
    # points behind the camera get a far-away placeholder so they can never fall in a radius
    out = np.where(front[:, None], xy / np.where(front, w, 1.0)[:, None], np.inf)
    return out, front


def _as_tensor(x, device: torch.device | None) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(x))
    if device is not None:
        t = t.to(device)
    return t.detach()


def _check(kpts, desc, name: str) -> None:
    if kpts.ndim != 2 or kpts.shape[1] != 2:
        raise ValueError(f"kpts{name} must be (N, 2), got shape {tuple(kpts.shape)}")
    if desc.ndim != 2 or desc.shape[0] != kpts.shape[0]:
        raise ValueError(f"desc{name} must be (N, D) with N = len(kpts{name}) = {kpts.shape[0]}, "
                         f"got shape {tuple(desc.shape)}")


@torch.no_grad()
def guided_match(kpts0, desc0, kpts1, desc1, H, radius: float = 8.0, ratio: float = 0.95,
                 chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Mutual-best descriptor matching restricted to a homography's symmetric transfer window.

    A keypoint j of image 1 is a candidate for i of image 0 when |H(k0_i) - k1_j| <= radius and
    |H^-1(k1_j) - k0_i| <= radius. Among candidates the highest cosine similarity wins if its
    descriptor distance sqrt(2 - 2 sim) is below ``ratio`` times the runner-up's (a lone
    candidate passes); the same rule from image 1 to image 0 must pick i back.
    Returns ``matches0`` int32 (N0,) (index into image 1, -1 for none) and ``scores0`` float32
    (N0,) (the similarity, 0 where unmatched).
    """
    device = desc0.device if isinstance(desc0, torch.Tensor) else None
    k0, k1 = _as_tensor(kpts0, device), _as_tensor(kpts1, device)
    d0, d1 = _as_tensor(desc0, device), _as_tensor(desc1, device)
    _check(k0, d0, "0")
    _check(k1, d1, "1")
    if d0.shape[1] != d1.shape[1]:
        raise ValueError(f"descriptor sizes differ: {d0.shape[1]} vs {d1.shape[1]}")
    Hn = np.asarray(H.cpu() if isinstance(H, torch.Tensor) else H, dtype=np.float64)
    if Hn.shape != (3, 3) or not np.isfinite(Hn).all():
        raise ValueError(f"H must be a finite 3x3 homography, got shape {Hn.shape}")
    sv = np.linalg.svd(Hn, compute_uv=False)
    if not sv[-1] > 1e-12 * sv[0]:  # relative test: pixel homographies have mixed scales
        raise ValueError("H is singular (not invertible)")
    if not (radius > 0 and 0 < ratio <= 1 and int(chunk) >= 1):
        raise ValueError(f"need radius > 0, 0 < ratio <= 1, chunk >= 1; got {radius}, {ratio}, {chunk}")
    n0, n1 = k0.shape[0], k1.shape[0]
    matches0 = np.full(n0, -1, dtype=np.int32)
    scores0 = np.zeros(n0, dtype=np.float32)
    if n0 == 0 or n1 == 0:
        return matches0, scores0

    # the 2-column projections are cheap in float64; only chunk x N1 blocks are float32
    k0n, k1n = k0.cpu().double().numpy(), k1.cpu().double().numpy()
    fwd, front = _project(Hn, k0n)                # H(k0): where image-0 points land in image 1
    bwd, _ = _project(np.linalg.inv(Hn), k1n)     # H^-1(k1); behind the camera: inf, never near
    t = dict(dtype=torch.float32, device=d0.device)
    fwd_t, bwd_t = torch.as_tensor(fwd, **t), torch.as_tensor(bwd, **t)
    k0_t, k1_t = torch.as_tensor(k0n, **t), torch.as_tensor(k1n, **t)
    d0, d1 = d0.to(**t), d1.to(**t)
    r, r2 = float(radius), float(radius) ** 2

    row_best = torch.full((n0,), -math.inf, **t)
    row_second = torch.full((n0,), -math.inf, **t)
    row_idx = torch.full((n0,), -1, dtype=torch.long, device=d0.device)
    # column statistics accumulate over chunks: best, its row, and the runner-up
    col_best = torch.full((n1,), -math.inf, **t)
    col_second = torch.full((n1,), -math.inf, **t)
    col_idx = torch.full((n1,), -1, dtype=torch.long, device=d0.device)
    # chunks of image-0 points taken in order of projected y only meet the image-1 points of a
    # y band (exact: the forward test fails outside it), so most of the N0 x N1 work is skipped
    order0 = np.flatnonzero(front)[np.argsort(fwd[front, 1], kind="stable")]
    order1 = np.argsort(k1n[:, 1], kind="stable")
    y1 = k1n[order1, 1]
    for s in range(0, len(order0), int(chunk)):
        rows_n = order0[s:s + int(chunk)]
        lo = np.searchsorted(y1, fwd[rows_n[0], 1] - r, "left")
        hi = np.searchsorted(y1, fwd[rows_n[-1], 1] + r, "right")
        if hi <= lo:
            continue
        rows = torch.as_tensor(rows_n, device=d0.device)
        cols = torch.as_tensor(order1[lo:hi], device=d0.device)
        f, k, b, q = fwd_t[rows], k1_t[cols], bwd_t[cols], k0_t[rows]
        dx, dy = f[:, :1] - k[:, 0], f[:, 1:] - k[:, 1]
        mask = dx * dx + dy * dy <= r2
        dx, dy = b[:, 0] - q[:, :1], b[:, 1] - q[:, 1:]
        mask &= dx * dx + dy * dy <= r2
        sim = (d0[rows] @ d1[cols].T).masked_fill_(~mask, -math.inf)
        del dx, dy, mask
        top, arg = sim.topk(min(2, len(cols)), dim=1)
        row_best[rows], row_idx[rows] = top[:, 0], cols[arg[:, 0]]
        if top.shape[1] == 2:
            row_second[rows] = top[:, 1]
        top, arg = sim.topk(min(2, len(rows)), dim=0)
        cb = top[0]
        cs = top[1] if top.shape[0] == 2 else torch.full_like(cb, -math.inf)
        pb, ps = col_best[cols], col_second[cols]
        # second best of the union of {best, second} from before and from this chunk
        col_second[cols] = torch.maximum(torch.minimum(cb, pb), torch.maximum(cs, ps))
        col_idx[cols] = torch.where(cb > pb, rows[arg[0]], col_idx[cols])
        col_best[cols] = torch.maximum(cb, pb)

    def passes(best: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        # Lowe's test on distances; a lone candidate has second = -inf, i.e. distance inf
        dist1 = (2 - 2 * best).clamp_min(0).sqrt()
        dist2 = (2 - 2 * second).clamp_min(0).sqrt()
        return torch.isfinite(best) & (dist1 < ratio * dist2)

    ok0 = passes(row_best, row_second)
    ok1 = passes(col_best, col_second)
    j = row_idx.clamp_min(0)
    ar = torch.arange(n0, device=d0.device)
    keep = ok0 & ok1[j] & (col_idx[j] == ar)
    m = torch.where(keep, row_idx, torch.full_like(row_idx, -1))
    matches0[:] = m.cpu().numpy().astype(np.int32)
    scores0[:] = torch.where(keep, row_best, torch.zeros_like(row_best)).cpu().numpy()
    return matches0, scores0
