"""Matching stage: features.h5 + pairs.txt -> matches.h5 (hloc layout, see ``features.h5io``).

Matches are mutual nearest neighbours in L2 descriptor distance, optionally filtered by Lowe's
ratio test and an absolute distance. The stage resumes: pairs already stored (either order)
are skipped; the crash-safety scheme is the one of ``h5io``.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from ..errors import UserError
from ..features import h5io
from ..features.confs import identity
from ..features.extractors import resolve_device
from .pairs import read_pairs

logger = logging.getLogger(__name__)

CACHE_IMAGES = 64  # descriptor sets kept in memory; pairs lists revisit images in runs


@torch.no_grad()
def mutual_nn(desc0: torch.Tensor, desc1: torch.Tensor, ratio: float | None = None,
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


def matcher_conf(feature_path: Path, ratio: float | None, max_distance: float | None) -> dict:
    """What a matches file records: the matcher settings and the features' own conf."""
    features = h5io.read_conf(feature_path)
    name = "matches-mutual-nn" + (f"-r{ratio:g}" if ratio else "") + \
        (f"-d{max_distance:g}" if max_distance else "")
    if features and "output" in features:
        name += f"_{features['output']}"
    return {"output": name, "matcher": "mutual-nn", "ratio": ratio,
            "max_distance": max_distance, "features": features}


def main(feature_path: Path, pairs_path: Path, match_path: Path, ratio: float | None = None,
         max_distance: float | None = None, device: str = "auto", overwrite: bool = False) -> Path:
    """Match every pair of ``pairs_path`` with ``mutual_nn`` into ``match_path``; returns it.

    Pairs whose images have no features (skipped at extraction) are left out with a warning.
    """
    feature_path, pairs_path, match_path = Path(feature_path), Path(pairs_path), Path(match_path)
    if ratio is not None and not 0 < ratio <= 1:
        raise UserError(f"--ratio must be in (0, 1], not {ratio}")
    if max_distance is not None and max_distance <= 0:
        raise UserError(f"--max-distance must be positive, not {max_distance}")
    if not feature_path.is_file():
        raise UserError(f"features file {feature_path} does not exist")
    pairs = read_pairs(pairs_path)
    dev = resolve_device(device)
    conf = identity(matcher_conf(feature_path, ratio, max_distance))
    with h5io.open_input(feature_path) as ff, h5io.open_output(match_path, "matches", conf, overwrite) as mf:
        have = set(h5io.list_names(ff))
        clash = h5io.key_collisions(n for p in pairs for n in p)
        for n, other in clash.items():
            logger.warning(f"warning: skipping the pairs of {n}: its matches.h5 key is the one "
                           f"of {other} ('/' is stored as '-'); rename one of them")
        todo, seen, missing = [], set(), set()
        for a, b in pairs:
            key = (a, b) if a <= b else (b, a)
            if a == b or key in seen or a in clash or b in clash:
                continue
            seen.add(key)
            if a not in have or b not in have:
                missing.update(n for n in (a, b) if n not in have)
                continue
            if not h5io.find_pair(mf, a, b):
                todo.append((a, b))
        if missing:
            logger.warning(f"warning: {len(missing)} image(s) of the pairs have no features "
                           f"(e.g. {sorted(missing)[0]}); their pairs are skipped")
        if not todo:
            logger.info(f"all {len(seen)} pairs already in {match_path}")
            return match_path
        cache: OrderedDict[str, torch.Tensor] = OrderedDict()

        def descriptors(name: str) -> torch.Tensor:
            if name in cache:
                cache.move_to_end(name)
                return cache[name]
            d = torch.from_numpy(np.ascontiguousarray(h5io.read_features(ff, name)["descriptors"].T))
            cache[name] = d = d.to(dev)
            if len(cache) > CACHE_IMAGES:
                cache.popitem(last=False)
            return d

        with logging_redirect_tqdm():
            for a, b in tqdm(todo, desc="match mutual-nn", unit="pair"):
                m0, s0 = mutual_nn(descriptors(a), descriptors(b), ratio, max_distance)
                h5io.write_matches(mf, a, b, m0.cpu().numpy().astype(np.int32), s0.cpu().numpy())
    return match_path
