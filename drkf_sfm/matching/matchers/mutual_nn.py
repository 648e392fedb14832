"""Mutual nearest neighbours in L2 descriptor distance, optionally with Lowe's ratio test and a
distance cap: the project's matcher since the first release, whose matches this fast path
reproduces exactly, ties included.

The definition: with ``D = (|a|^2 + |b|^2 - (2a) . b).clamp(0)`` computed in float32, row i
matches ``j = argmin_j D[i, j]`` (``topk`` order on ties) if i is the first row attaining the
minimum of column j. Materialising D costs four passes over the N x M matrix on top of the
matrix product. Here only ``G = (2a) . b`` is formed and its row and column maxima (and
runners-up) are read off; a decision is taken from G alone when a rigorous float32 rounding
bound shows D cannot order those entries differently, and only the rows or columns that are
near a tie (a few per pair, if any) get their exact D entries computed the original way.
"""

from __future__ import annotations

import math
import threading
from types import MappingProxyType

import torch

from ...errors import UserError
from .base import BaseMatcher, Features

CHUNK = 4096          # rows of the similarity matrix held at once (memory: CHUNK x M floats)
_U = 2.0 ** -24       # float32 unit roundoff
_SLACK = 1e-6         # relative slack on the ratio-test bounds (covers float32 ratio**2 * second)


class MutualNN(BaseMatcher):
    """``ratio``: keep a match only if d1 < ratio * d2 (nearest vs second nearest in image 1);
    ``max_distance``: keep only d1 <= max_distance (unit descriptors: 0..2)."""

    default_conf = MappingProxyType({"ratio": None, "max_distance": None})
    thread_safe = True  # the product buffer is per thread

    def check_conf(self) -> None:
        ratio, dist = self.conf["ratio"], self.conf["max_distance"]
        if ratio is not None and not (isinstance(ratio, (int, float)) and 0 < ratio <= 1):
            raise UserError(f"--ratio must be in (0, 1], not {ratio}")
        if dist is not None and not (isinstance(dist, (int, float)) and dist > 0):
            raise UserError(f"--max-distance must be positive, not {dist}")

    def output_suffix(self) -> str:
        ratio, dist = self.conf["ratio"], self.conf["max_distance"]
        return (f"-r{ratio:g}" if ratio else "") + (f"-d{dist:g}" if dist else "")

    def prepare(self, features: Features) -> Features:
        d = features["descriptors"].float()
        return {**features, "descriptors": d, "sq": (d * d).sum(1)}

    def match(self, data0: Features, data1: Features) -> tuple[torch.Tensor, torch.Tensor]:
        # one product buffer per matcher and thread, reused pair after pair; setdefault makes
        # threads racing on the first call share one threading.local
        local = self.__dict__.get("_local") or self.__dict__.setdefault("_local", threading.local())
        workspace = local.__dict__.setdefault("workspace", [])
        return mutual_nn(data0["descriptors"], data1["descriptors"], self.conf["ratio"],
                         self.conf["max_distance"], sq0=data0.get("sq"), sq1=data1.get("sq"),
                         workspace=workspace)


def _f64(x: torch.Tensor) -> torch.Tensor:
    return x.double()


@torch.no_grad()
def mutual_nn(desc0: torch.Tensor, desc1: torch.Tensor, ratio: float | None = None,
              max_distance: float | None = None, chunk: int = CHUNK, *,
              sq0: torch.Tensor | None = None, sq1: torch.Tensor | None = None,
              workspace: list | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Mutual nearest neighbours of (N, D) and (M, D) descriptors in L2 distance.

    Returns ``matches0`` int64 (N,) (index into desc1, -1 for none) and ``scores0`` float32 (N,)
    = 1 - d^2 / 4 (= (1 + cos) / 2 for unit descriptors; 0 where unmatched), on desc0's device.
    ``ratio``: keep a match only if d1 < ratio * d2 (nearest vs second nearest in desc1).
    ``max_distance``: keep only d1 <= max_distance. Rows are processed in chunks of ``chunk``
    so memory stays at chunk x M. ``sq0`` / ``sq1``: the squared norms ``(d * d).sum(1)`` of the
    float32 descriptors, when the caller has them cached. ``workspace``: a list the function
    keeps its product buffer in between calls (a fresh 64 MB array costs page faults each time).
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
    sq0 = (d0 * d0).sum(1) if sq0 is None else sq0.to(dev)
    sq1 = (d1 * d1).sum(1) if sq1 is None else sq1.to(dev)
    amin, amax, bmin, bmax = torch.stack([sq0.min(), sq0.max(), sq1.min(), sq1.max()]).tolist()
    # |computed D - (a + b - G)| <= u (2 (a + b) + |G|) for the two float32 roundings, and
    # |G| <= 2 |a|^0.5 |b|^0.5 up to the product's own rounding; x4 for the float64 margins.
    # Non-finite descriptors make it NaN: every comparison fails and all goes the exact way.
    err = 4 * _U * (amax + bmax + 2 * math.sqrt(max(amax * bmax, 0.0))) + 1e-30
    single = n <= chunk

    best = torch.empty(n, dtype=torch.float32, device=dev)     # exact D at the row's choice
    best_j = torch.empty(n, dtype=torch.int64, device=dev)
    ratio_ok = torch.ones(n, dtype=torch.bool, device=dev)
    col_v1 = torch.full((m,), -math.inf, device=dev)           # largest G of each column
    col_v2 = torch.full((m,), -math.inf, device=dev)           # largest G of the other rows
    col_i = torch.zeros(m, dtype=torch.int64, device=dev)
    g_kept = None
    for i0 in range(0, n, chunk):
        a = sq0[i0:i0 + chunk]
        g = _product(d0[i0:i0 + chunk], d1, workspace)         # the original's product, bit for bit
        v1, j1, v2 = _top2(g, 1)
        b1 = (a + sq1[j1] - v1).clamp_(min=0)
        if m > 1:
            # Any other j: D >= a + min|b|^2 - v2 - err, so the choice is the unique minimum
            # (the original's topk picks it, no tie) when that bound exceeds the chosen D.
            low = _f64(a) + bmin - _f64(v2) - err
            sure = low > _f64(b1)
            if ratio is not None:
                # the original's second-smallest D lies in [max(low, 0), high]
                high = (_f64(a) + bmax - _f64(v2) + err).clamp(min=0)
                q = float(ratio) ** 2
                passes = _f64(b1) < q * low.clamp(min=0) * (1 - _SLACK)
                fails = _f64(b1) >= q * high * (1 + _SLACK)
                sure &= passes | fails
                rok = passes
            else:
                rok = torch.ones_like(sure)
        else:
            sure = torch.isfinite(b1)
            rok = torch.ones_like(sure)
        near = torch.nonzero(~sure).flatten()
        if near.numel():
            exact = (a[near, None] + sq1[None] - g[near]).clamp_(min=0)
            top = exact.topk(min(2, m), dim=1, largest=False)
            b1[near], j1[near] = top.values[:, 0], top.indices[:, 0]
            if ratio is not None:
                second = top.values[:, 1] if m > 1 else torch.full_like(top.values[:, 0], math.inf)
                rok[near] = top.values[:, 0] < (ratio ** 2) * second
        best[i0:i0 + chunk], best_j[i0:i0 + chunk], ratio_ok[i0:i0 + chunk] = b1, j1, rok

        c1, ci, c2 = _top2(g, 0)
        col_v2 = torch.maximum(torch.maximum(col_v2, c2), torch.minimum(col_v1, c1))
        col_i = torch.where(c1 > col_v1, ci + i0, col_i)       # ties keep the earlier row
        col_v1 = torch.maximum(col_v1, c1)
        if single:
            g_kept = g

    # Mutual check: is row i the first row attaining column j's minimum of D?
    idx = torch.arange(n, device=dev)
    j = best_j
    top_i = col_i[j]
    d_top = (sq0[top_i] + sq1[j] - col_v1[j]).clamp_(min=0)  # exact D of the column's top row
    own = top_i == idx
    sure_yes = own & ((amin + _f64(sq1[j]) - _f64(col_v2[j]) - err) > _f64(best))
    sure_no = ~own & (d_top < best)
    mutual = sure_yes
    unsure = torch.nonzero(~(sure_yes | sure_no)).flatten()
    if unsure.numel():
        need = torch.unique(j[unsure])
        first = _column_argmin(d0, d1, sq0, sq1, need, chunk, g_kept)
        pos = torch.searchsorted(need, j[unsure])
        mutual[unsure] = first[pos] == unsure

    keep = mutual & ratio_ok
    if max_distance is not None:
        keep &= best <= max_distance ** 2
    matches0[keep] = best_j[keep]
    scores0[keep] = (1.0 - best[keep] / 4.0).clamp(0.0, 1.0)
    return matches0, scores0


def _column_argmin(d0: torch.Tensor, d1: torch.Tensor, sq0: torch.Tensor, sq1: torch.Tensor,
                   cols: torch.Tensor, chunk: int, g_kept: torch.Tensor | None) -> torch.Tensor:
    """First row attaining the minimum of the exact D in each of ``cols``, as the original
    computed it (chunk by chunk, an earlier chunk keeping ties)."""
    col_best = torch.full((len(cols),), math.inf, device=d0.device)
    col_row = torch.full((len(cols),), -1, dtype=torch.int64, device=d0.device)
    for i0 in range(0, d0.shape[0], chunk):
        g = g_kept if g_kept is not None else _product(d0[i0:i0 + chunk], d1, None)
        exact = (sq0[i0:i0 + chunk, None] + sq1[None, cols] - g[:, cols]).clamp_(min=0)
        cmin, cidx = exact.min(dim=0)
        better = cmin < col_best
        col_best = torch.where(better, cmin, col_best)
        col_row = torch.where(better, cidx + i0, col_row)
    return col_row


def _product(d0: torch.Tensor, d1: torch.Tensor, workspace: list | None) -> torch.Tensor:
    """``(2.0 * d0) @ d1.T``, the expression of the original, into a reused buffer."""
    n, m = d0.shape[0], d1.shape[0]
    if workspace is None:
        return (2.0 * d0) @ d1.T
    if not workspace or workspace[0].numel() < n * m or workspace[0].device != d0.device:
        workspace[:] = [torch.empty(n * m, dtype=torch.float32, device=d0.device)]
    out = workspace[0][:n * m].view(n, m)
    return torch.matmul(2.0 * d0, d1.T, out=out)


_BLOCK = 64


def _top2(g: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Largest value, its index (first on ties) and the largest of the others along ``dim``.

    One pass over ``g`` (block maxima, no index tracking: ``max(dim=0)`` with indices is 10x
    slower than ``amax``), then work on the winning block only.
    """
    x = g if dim == 1 else g.T                       # reduce along x's rows; g.T is a view
    r, m = x.shape
    nb = m // _BLOCK
    if nb < 2:
        v1, j1 = x.max(dim=1)
        others = x.clone()
        others[torch.arange(r, device=x.device), j1] = -math.inf
        return v1, j1, others.amax(dim=1) if m > 1 else torch.full_like(v1, -math.inf)
    m0 = nb * _BLOCK
    if dim == 1:
        blocks = x[:, :m0].unflatten(1, (nb, _BLOCK)).amax(dim=2)
    else:                                            # reduce over rows of g, contiguous columns
        blocks = g[:m0].unflatten(0, (nb, _BLOCK)).amax(dim=1).T.contiguous()
    if m0 < m:
        blocks = torch.cat([blocks, x[:, m0:].amax(dim=1, keepdim=True)], dim=1)
    rows = torch.arange(r, device=x.device)
    _, bj = blocks.max(dim=1)
    idx = bj[:, None] * _BLOCK + torch.arange(_BLOCK, device=x.device)[None]
    inside = idx < m
    win = x.gather(1, idx.clamp_(max=m - 1)).masked_fill_(~inside, -math.inf)
    v1, wj = win.max(dim=1)
    win[rows, wj] = -math.inf
    blocks[rows, bj] = -math.inf
    v2 = torch.maximum(win.amax(dim=1), blocks.amax(dim=1))
    return v1, bj * _BLOCK + wj, v2
