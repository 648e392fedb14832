"""BEV pair sampling: candidate pairs, rotation bins, the seeded draw and the synthetic-roll plan.

- **Pairs.** Candidates are registered pairs (image0 < image1 by name) whose centres are
  ``min_dist``..``max_dist`` metres apart and share at least ``min_covisible`` observed 3D
  points. Bin k holds angles in ``[k bin_deg, (k+1) bin_deg)``; each bin keeps up to
  ``pairs_per_bin`` candidates drawn without replacement with ``numpy.random.default_rng(seed)``.
- **Synthetic roll.** A lawn-mower survey only fills the bins near 0 and 180 degrees. Every bin
  short of ``pairs_per_bin`` is topped up with candidates (drawn with a second, seeded
  generator) whose second picture is rotated in-plane by ``phi = target - rotation_deg``
  (target uniform inside the bin) about its principal point on an expanded canvas
  (``geometry.roll_camera``; ``build`` renders the picture and its depth).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from ...errors import UserError
from .geometry import View, inplane_angle_deg

# Shared observed 3D points below which a pair is not worth matching: a few dozen points
# already mean a clear overlap in these sparse models (~500 observations per image).
DEFAULT_MIN_COVISIBLE = 30


def num_bins(bin_deg: float) -> int:
    """Bins covering [0, 360)."""
    if not 0 < bin_deg <= 360:
        raise UserError(f"--bin-deg must be in (0, 360], not {bin_deg}")
    return int(math.ceil(360.0 / bin_deg - 1e-9))


def bin_index(rotation_deg: float, bin_deg: float) -> int:
    """Bin of an angle in [0, 360): ``floor(angle / bin_deg)``."""
    return min(int((rotation_deg % 360.0) // bin_deg), num_bins(bin_deg) - 1)


def bin_label(k: int, bin_deg: float) -> str:
    """Key of bin ``k`` in JSON: its lower edge in degrees (``"0"``, ``"10"``, ``"22.5"``)."""
    return f"{k * bin_deg:g}"


@dataclass(frozen=True)
class Candidate:
    """A pair that passed the distance and co-visibility rules (image0 < image1)."""

    image0: str
    image1: str
    rotation_deg: float
    distance_m: float
    covisible: int


def candidate_pairs(views: Mapping[str, View], min_dist: float = 20.0, max_dist: float = 50.0,
                    min_covisible: int = DEFAULT_MIN_COVISIBLE) -> list[Candidate]:
    """All pairs min_dist <= |C0 - C1| <= max_dist metres sharing >= min_covisible points,
    sorted by (image0, image1)."""
    if min_dist > max_dist:
        raise UserError(f"--min-dist ({min_dist}) is larger than --max-dist ({max_dist})")
    names = sorted(views)
    out = []
    for i, a in enumerate(names):
        va = views[a]
        for b in names[i + 1:]:
            vb = views[b]
            d = float(np.linalg.norm(va.center - vb.center))
            if not min_dist - 1e-9 <= d <= max_dist + 1e-9:  # inclusive, despite rounding
                continue
            shared = len(va.point_ids & vb.point_ids)
            if shared < min_covisible:
                continue
            out.append(Candidate(a, b, inplane_angle_deg(va.R, vb.R), d, shared))
    return out


def bin_candidates(candidates: Iterable[Candidate], bin_deg: float) -> list[list[Candidate]]:
    """Candidates grouped by rotation bin (list index = bin), each in input order."""
    bins: list[list[Candidate]] = [[] for _ in range(num_bins(bin_deg))]
    for c in candidates:
        bins[bin_index(c.rotation_deg, bin_deg)].append(c)
    return bins


def sample_pairs(candidates: Sequence[Candidate], bin_deg: float = 10.0,
                 pairs_per_bin: int = 25, seed: int = 0) -> list[Candidate]:
    """Up to ``pairs_per_bin`` candidates per bin, drawn without replacement, seeded.

    The draw depends only on the candidates (sorted first), ``bin_deg``, cap and seed.
    Returned in bin order, then in drawn order.
    """
    if pairs_per_bin < 1:
        raise UserError(f"--pairs-per-bin must be at least 1, not {pairs_per_bin}")
    rng = np.random.default_rng(seed)
    ordered = sorted(candidates, key=lambda c: (c.image0, c.image1))
    out: list[Candidate] = []
    for members in bin_candidates(ordered, bin_deg):
        if not members:
            continue
        take = rng.permutation(len(members))[:pairs_per_bin]
        out.extend(members[i] for i in take)
    return out


@dataclass(frozen=True)
class SyntheticPlan:
    """A real candidate whose image1 gets rolled by ``roll_deg`` to land in bin ``bin``."""

    source: Candidate
    roll_deg: float
    target_deg: float
    bin: int


def plan_synthetic(candidates: Sequence[Candidate], selected: Sequence[Candidate],
                   bin_deg: float = 10.0, pairs_per_bin: int = 25, seed: int = 0
                   ) -> list[SyntheticPlan]:
    """Synthetic pairs that top every bin up to ``pairs_per_bin`` (seeded, deterministic).

    Sources are drawn without replacement per bin (with replacement only when a bin needs more
    than there are candidates); the target angle is uniform inside the bin.
    """
    if not candidates:
        return []
    rng = np.random.default_rng([seed, 1])  # its own stream: the real draw is unaffected
    ordered = sorted(candidates, key=lambda c: (c.image0, c.image1))
    have = [0] * num_bins(bin_deg)
    for c in selected:
        have[bin_index(c.rotation_deg, bin_deg)] += 1
    plans = []
    for k, n in enumerate(have):
        need = pairs_per_bin - n
        if need <= 0:
            continue
        idx = rng.choice(len(ordered), size=need, replace=need > len(ordered))
        lo, hi = k * bin_deg, min((k + 1) * bin_deg, 360.0)
        for i in idx:
            src = ordered[int(i)]
            target = float(rng.uniform(lo, hi))
            # round the roll so the picture's name is stable; keep the target inside the bin
            roll = round((target - src.rotation_deg) % 360.0, 3)
            target = (src.rotation_deg + roll) % 360.0
            if bin_index(target, bin_deg) != k:
                roll = round((lo + 0.5 * (hi - lo) - src.rotation_deg) % 360.0, 3)
                target = (src.rotation_deg + roll) % 360.0
            plans.append(SyntheticPlan(src, roll, target, k))
    return plans


def synthetic_name(source: str, roll_deg: float) -> str:
    """Name (and relative path) of ``source`` rolled by ``roll_deg``."""
    return f"synthetic/{Path(source).stem}_roll{roll_deg:07.3f}.png"
