"""Matching metrics: the D2-Net / HPatches mean matching accuracy (MMA).

Protocol (Dusmanu et al., D2-Net, ``hpatches_sequences``): match the descriptors of a pair with
mutual nearest neighbours, project every matched image-1 keypoint with the ground-truth
homography and call the match correct when it lands within ``t`` px of its partner. A pair's
score is the fraction of its matches that are correct (0 when it has no matches); MMA(t) is the
mean of that score over pairs, not over matches, so every pair weighs the same.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

THRESHOLDS: tuple[int, ...] = tuple(range(1, 11))


def project(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Apply the 3x3 homography ``H`` to points ``xy`` (N, 2); returns (N, 2) float64.

    Points that land on or behind the line at infinity get +inf, so they are never "correct".
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    hom = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ np.asarray(H, dtype=np.float64).T
    w = hom[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = hom[:, :2] / w
    out[(w[:, 0] <= 1e-12) | ~np.isfinite(out).all(1)] = np.inf
    return out


def match_errors(kp0: np.ndarray, kp1: np.ndarray, matches0: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Reprojection error (px) of each mutual match; ``matches0`` (N,) indexes ``kp1`` or is -1."""
    matches0 = np.asarray(matches0).reshape(-1)
    valid = matches0 >= 0
    if not valid.any():
        return np.zeros(0)
    proj = project(H, np.asarray(kp0)[valid])
    return np.linalg.norm(proj - np.asarray(kp1, dtype=np.float64)[matches0[valid]], axis=1)


def pair_accuracy(errors: np.ndarray, thresholds: tuple[int, ...] = THRESHOLDS) -> np.ndarray:
    """Fraction of matches with error <= t for each threshold (T,); all 0 when there are no matches."""
    errors = np.asarray(errors, dtype=np.float64)
    if errors.size == 0:
        return np.zeros(len(thresholds))
    return np.array([(errors <= t).mean() for t in thresholds])


@dataclass
class PairResult:
    """One evaluated pair: its accuracy curve and counts."""

    sequence: str
    target: str
    group: str
    accuracy: np.ndarray  # (T,) fraction of correct matches per threshold
    n_keypoints: tuple[int, int]
    n_matches: int
    rotation_deg: float | None = None  # in-plane rotation of the ground truth, [0, 360)
    info: dict = field(default_factory=dict)  # what the matcher said of the pair (steer_power)

    def to_dict(self) -> dict:
        out = {"sequence": self.sequence, "target": self.target, "group": self.group,
               "accuracy": [round(float(a), 6) for a in self.accuracy],
               "n_keypoints": list(self.n_keypoints), "n_matches": self.n_matches}
        if self.rotation_deg is not None:
            out["rotation_deg"] = round(float(self.rotation_deg), 2)
        return {**out, **self.info}


def rotation_deg(H: np.ndarray, centre: tuple[float, float]) -> float:
    """In-plane rotation of homography ``H`` at reference pixel ``centre``, from its local
    Jacobian: degrees in [0, 360), counter-clockwise as displayed (the sense of ``np.rot90``,
    of the rotated split's angles and of steerer powers; y points down, hence the sign)."""
    c = np.array([centre], np.float64)
    e = 1.0
    p0, px, py = (project(H, c + d)[0] for d in ((0, 0), (e, 0), (0, e)))
    j = np.stack([(px - p0) / e, (py - p0) / e], 1)  # columns: images of the x and y axes
    return float(-np.degrees(np.arctan2(j[1, 0] - j[0, 1], j[0, 0] + j[1, 1])) % 360.0)


@dataclass
class MMAAccumulator:
    """Collects ``PairResult``s of one method on one split and summarises them."""

    thresholds: tuple[int, ...] = THRESHOLDS
    pairs: list[PairResult] = field(default_factory=list)
    # keypoints per distinct image, so a reference shared by five pairs counts once (as D2-Net)
    image_keypoints: dict[str, int] = field(default_factory=dict)
    image_groups: dict[str, str] = field(default_factory=dict)

    def add(self, result: PairResult, keys: tuple[str, str] | None = None) -> None:
        """Record a pair; ``keys`` name its two images for the per-image keypoint mean."""
        self.pairs.append(result)
        if keys is not None:
            for key, n in zip(keys, result.n_keypoints):
                self.image_keypoints[key] = n
                self.image_groups[key] = result.group

    def summary(self, pairs: list[PairResult] | None = None) -> dict:
        """MMA per threshold, mean keypoints per image, mean mutual matches per pair."""
        group = None
        if pairs is None:
            pairs = self.pairs
        elif pairs and len({p.group for p in pairs}) == 1:
            group = pairs[0].group
        if not pairs:
            return {"n_pairs": 0, "mma": {str(t): 0.0 for t in self.thresholds},
                    "mean_keypoints": 0.0, "mean_matches": 0.0}
        acc = np.stack([p.accuracy for p in pairs]).mean(0)
        at3 = self.thresholds.index(3) if 3 in self.thresholds else None
        counts = [n for k, n in self.image_keypoints.items()
                  if group is None or self.image_groups[k] == group]
        if not counts:  # pairs added without image keys: fall back to both images of each pair
            counts = [k for p in pairs for k in p.n_keypoints]
        return {
            "n_pairs": len(pairs),
            "mma": {str(t): round(float(a), 6) for t, a in zip(self.thresholds, acc)},
            "mean_keypoints": round(float(np.mean(counts)), 2),
            "mean_matches": round(float(np.mean([p.n_matches for p in pairs])), 2),
            **({"mean_correct_3px": round(float(np.mean([p.n_matches * p.accuracy[at3] for p in pairs])), 2)}
               if at3 is not None else {}),
        }

    def summary_by_rotation(self, width: int = 30) -> dict[str, dict]:
        """``summary`` per ``width``-degree bin of the pairs' rotation ("0-30", ...), empty bins
        left out; empty when no pair has a rotation."""
        bins: dict[int, list[PairResult]] = {}
        for p in self.pairs:
            if p.rotation_deg is not None:
                bins.setdefault(int(p.rotation_deg // width) * width, []).append(p)
        return {f"{b}-{b + width}": self.summary(bins[b]) for b in sorted(bins)}

    def summary_by_group(self) -> dict[str, dict]:
        """``summary`` per group (HPatches ``i``/``v``); empty when there is only one group."""
        groups = sorted({p.group for p in self.pairs})
        if len(groups) < 2:
            return {}
        return {g: self.summary([p for p in self.pairs if p.group == g]) for g in groups}
