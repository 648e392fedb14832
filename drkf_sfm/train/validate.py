"""A quick validation metric for training on held-out photos: keypoint MMA of mutual-NN matches.

Pairs are made like the training pairs (upright: rotation within +-10 degrees; rotated: 0-360).
Cheap enough to run after every stage; the homography benchmark is the real evaluation. A
steered student is matched as the steered matcher does: view 0's descriptors at every steerer
power, keeping the power with the most mutual matches.
"""

from __future__ import annotations

import numpy as np
import torch

from .data import HomographyPairs
from .losses import warp_points


@torch.no_grad()
def _mutual(d0: torch.Tensor, d1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    sim = d0 @ d1.t()
    nn01, nn10 = sim.argmax(1), sim.argmax(0)
    return nn01, nn10[nn01] == torch.arange(len(nn01))


def keypoint_mma(model, images: list[np.ndarray], n_pairs: int = 32, crop: int = 320,
                 rotated: bool = True, seed: int = 1234, threshold: float | tuple = 3.0,
                 max_keypoints: int = 512, steerer=None) -> float | tuple[float, ...]:
    """MMA at ``threshold`` px of mutual-NN matches between extracted keypoints (the real use),
    over the powers of ``steerer`` if given.

    A tuple of thresholds gives a tuple of MMAs from the same matches.
    """
    thresholds = threshold if isinstance(threshold, tuple) else (threshold,)

    data = HomographyPairs(images, crop=crop, seed=seed, max_rotation=360.0 if rotated else 10.0)
    scores = []
    for i in range(n_pairs):
        img0, img1, H, m0, m1 = (t[None] for t in data[i][:5])
        k0 = model.extract(img0 * m0, max_keypoints=max_keypoints)
        k1 = model.extract(img1 * m1, max_keypoints=max_keypoints)
        if len(k0["keypoints"]) == 0 or len(k1["keypoints"]) == 0:
            scores.append([0.0] * len(thresholds))
            continue
        powers = range(steerer.order) if steerer is not None else [0]
        d0 = [steerer.steer(k0["descriptors"], k) if steerer is not None else k0["descriptors"]
              for k in powers]
        nn01, mutual = max((_mutual(d, k1["descriptors"]) for d in d0), key=lambda r: int(r[1].sum()))
        if mutual.sum() == 0:
            scores.append([0.0] * len(thresholds))
            continue
        proj = warp_points(H, k0["keypoints"][None])[0]
        err = (proj[mutual] - k1["keypoints"][nn01[mutual]]).norm(dim=1)
        scores.append([float((err < t).float().mean()) for t in thresholds])
    means = tuple(float(v) for v in np.mean(scores, axis=0))
    return means if isinstance(threshold, tuple) else means[0]


def held_out_metrics(model, images: list[np.ndarray], steerer=None) -> dict[str, float]:
    """The model card's validation: ``kp_mma{1,3}_{upright,rotated}`` on ``images``."""
    out = {}
    for split in ("upright", "rotated"):
        at1, at3 = keypoint_mma(model, images, rotated=split == "rotated", threshold=(1.0, 3.0),
                                steerer=steerer)
        out.update({f"kp_mma1_{split}": round(at1, 3), f"kp_mma3_{split}": round(at3, 3)})
    return out


def describe(metrics: dict[str, float]) -> str:
    """One line of ``held_out_metrics``."""
    return (f"MMA@1/3px upright {metrics['kp_mma1_upright']:.3f}/{metrics['kp_mma3_upright']:.3f} "
            f"rotated {metrics['kp_mma1_rotated']:.3f}/{metrics['kp_mma3_rotated']:.3f}")
