"""The mutual-NN matcher as first released (drkf_sfm/matching/match.py at c018d1e), kept
verbatim as the reference that the fast ``matchers.mutual_nn`` must reproduce exactly."""

from __future__ import annotations

import torch


@torch.no_grad()
def reference_mutual_nn(desc0: torch.Tensor, desc1: torch.Tensor, ratio: float | None = None,
                        max_distance: float | None = None, chunk: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
    """Mutual nearest neighbours of (N, D) and (M, D) descriptors in L2 distance.

    Returns ``matches0`` int64 (N,) (index into desc1, -1 for none) and ``scores0`` float32 (N,)
    = 1 - d^2 / 4 (= (1 + cos) / 2 for unit descriptors; 0 where unmatched), on desc0's device.
    ``ratio``: keep a match only if d1 < ratio * d2 (nearest vs second nearest in desc1).
    ``max_distance``: keep only d1 <= max_distance. Rows are processed in chunks of ``chunk``
    so memory stays at chunk x M.
    """
    n, m = desc0.shape[0], desc1.shape[0]
    dev = desc0.device
    matches0 = torch.full((n,), -1, dtype=torch.int64, device=dev)
    scores0 = torch.zeros(n, dtype=torch.float32, device=dev)
    if n == 0 or m == 0:
        return matches0, scores0
    if desc0.shape[1] != desc1.shape[1]:
        raise ValueError(f"descriptor sizes differ: {desc0.shape[1]} vs {desc1.shape[1]}")
    d0, d1 = desc0.float(), desc1.to(dev).float()
    sq0, sq1 = (d0 * d0).sum(1), (d1 * d1).sum(1)
    best = torch.empty(n, device=dev)
    second = torch.full((n,), float("inf"), device=dev)
    best_j = torch.empty(n, dtype=torch.int64, device=dev)
    col_best = torch.full((m,), float("inf"), device=dev)
    col_i = torch.full((m,), -1, dtype=torch.int64, device=dev)
    for i0 in range(0, n, chunk):
        dist2 = (sq0[i0:i0 + chunk, None] + sq1[None] - 2.0 * d0[i0:i0 + chunk] @ d1.T).clamp_(min=0)
        top = dist2.topk(min(2, m), dim=1, largest=False)
        best[i0:i0 + chunk], best_j[i0:i0 + chunk] = top.values[:, 0], top.indices[:, 0]
        if m > 1:
            second[i0:i0 + chunk] = top.values[:, 1]
        cmin, cidx = dist2.min(dim=0)
        better = cmin < col_best  # strict: on ties the earlier row keeps the column
        col_best = torch.where(better, cmin, col_best)
        col_i = torch.where(better, cidx + i0, col_i)
    keep = col_i[best_j] == torch.arange(n, device=dev)
    if ratio is not None:
        keep &= best < (ratio ** 2) * second
    if max_distance is not None:
        keep &= best <= max_distance ** 2
    matches0[keep] = best_j[keep]
    scores0[keep] = (1.0 - best[keep] / 4.0).clamp(0.0, 1.0)
    return matches0, scores0
