"""Fitting a steerer to a fixed descriptor from exact quarter turns of training photos.

Each photo I is turned by ``np.rot90`` (no resampling: the only difference between the four
copies is the network's own response); the extractor's own top keypoints of I are described at
their exact positions in all four copies, giving per point ``views[p, k] = desc(rot90^k I, x)``.
An order-8 steerer (C8, 45-degree steps) adds the odd steps, turned on an expanded canvas
(bilinear resampling, black corners) as the rotated benchmark does.
A held-out split of the points (by photo, so no photo is on both sides) measures the fit: the
cosine of ``S_k desc(I, x)`` with ``desc(rot90^k I, x)`` against the unsteered cosine.

Two shapes: ``separate`` fits S_90, S_180 and S_270 each on its own turn; ``powers`` fits one
S on every consecutive pair of turns (k -> k+1, 3 -> 0) and uses S^k. Two fits: orthogonal
Procrustes (norm-preserving) and least squares.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterable

import numpy as np
import torch
from tqdm import tqdm

from ..errors import UserError
from ..features.rotation import rotate_image
from ..models.keypoints import rot90_points
from .steerer import Steerer

log = logging.getLogger(__name__)

METHODS = ("procrustes", "lstsq")
SHAPES = ("separate", "powers")
ORDERS = (4, 8)
MATCH_RADIUS = 1.0  # px: a detection-only extractor's point must be re-detected this close


def turned(gray: np.ndarray, kp: np.ndarray, step: int, order: int) -> tuple[np.ndarray, np.ndarray]:
    """``gray`` turned ``step`` of ``order`` steps counter-clockwise and where ``kp`` land:
    exact ``np.rot90`` for quarter turns, an expanded canvas otherwise."""
    angle = 360.0 * step / order
    if angle % 90 == 0:
        k = int(angle // 90)
        h, w = gray.shape
        return (np.ascontiguousarray(np.rot90(gray, k)),
                rot90_points(torch.from_numpy(kp), k, w, h).numpy())
    image, R = rotate_image(gray, angle)
    pts = np.concatenate([kp, np.ones((len(kp), 1), np.float32)], 1) @ R[:2].T
    return image, pts.astype(np.float32)


def describe_turns(extractor, gray: np.ndarray, max_points: int, order: int = 4) -> np.ndarray:
    """(P, order, D): the extractor's top ``max_points`` keypoints of ``gray`` described in
    each turn of it (``turned``) at their turned positions. Extractors that cannot describe
    given points keep only the points they re-detect within ``MATCH_RADIUS`` in every turn."""
    if order not in ORDERS:
        raise UserError(f"a steerer's order is one of {ORDERS} (steps of 90 or 45 degrees), not {order}")
    feats = extractor(gray)
    kp = feats["keypoints"][:max_points]
    if len(kp) == 0:
        return np.zeros((0, order, extractor.descriptor_dim or 0), np.float32)
    try:
        views = [extractor.describe(*turned(gray, kp, k, order)) for k in range(order)]
    except NotImplementedError:
        views, keep = [feats["descriptors"][:max_points]], np.ones(len(kp), bool)
        for k in range(1, order):
            image, target = turned(gray, kp, k, order)
            other = extractor(image)
            d = np.linalg.norm(target[:, None] - other["keypoints"][None], axis=2)
            j = d.argmin(1)
            keep &= d[np.arange(len(kp)), j] <= MATCH_RADIUS
            views.append(other["descriptors"][j])
        views = [v[keep] for v in views]
    return np.stack(views, 1).astype(np.float32)


def collect(extractor, images: Iterable[Path], size: int = 1024, max_points: int = 1024,
            progress: bool = True, order: int = 4) -> list[np.ndarray]:
    """``describe_turns`` of every photo (read gray, long side shrunk to ``size``)."""
    from ..features.extract import resize_image
    from ..features.images import read_image

    out = []
    for path in tqdm(list(images), desc=f"steerer data {extractor.name}", unit="photo",
                     disable=not progress):
        # read_image gives uint8 gray, as the extraction stage sees the photo
        out.append(describe_turns(extractor, resize_image(read_image(path), size), max_points, order))
    return out


def fit_matrix(a: np.ndarray, b: np.ndarray, method: str = "procrustes") -> np.ndarray:
    """S (D, D) with ``b ~ a @ S.T`` for rows of descriptors ``a``, ``b`` (N, D)."""
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    if method == "procrustes":
        u, _, vt = np.linalg.svd(b64.T @ a64)
        return (u @ vt).astype(np.float32)
    if method == "lstsq":
        return np.linalg.lstsq(a64, b64, rcond=None)[0].T.astype(np.float32)
    raise UserError(f"unknown steerer fit {method!r}; choose from {', '.join(METHODS)}")


def fit_matrices(views: np.ndarray, method: str = "procrustes", shape: str = "separate") -> np.ndarray:
    """(order, D, D): identity, then the matrix of each step, from ``views`` (P, order, D)."""
    order, d = views.shape[1], views.shape[2]
    if shape == "separate":
        mats = [fit_matrix(views[:, 0], views[:, k], method) for k in range(1, order)]
    elif shape == "powers":
        a = np.concatenate([views[:, k] for k in range(order)])
        b = np.concatenate([views[:, (k + 1) % order] for k in range(order)])
        s = fit_matrix(a, b, method).astype(np.float64)
        mats = [np.linalg.matrix_power(s, k).astype(np.float32) for k in range(1, order)]
    else:
        raise UserError(f"unknown steerer shape {shape!r}; choose from {', '.join(SHAPES)}")
    return np.stack([np.eye(d, dtype=np.float32), *mats])


def cosines(views: np.ndarray, matrices: np.ndarray | None) -> list[float]:
    """Mean cosine of (steered) ``desc(I, x)`` with its turned view, for every step k >= 1."""
    out = []
    for k in range(1, views.shape[1]):
        a = views[:, 0] if matrices is None else views[:, 0] @ matrices[k].T
        a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
        out.append(round(float((a * views[:, k]).sum(1).mean()), 4))
    return out


def fit(per_photo: list[np.ndarray], features: str, method: str = "procrustes",
        shape: str = "separate", holdout: float = 0.2, seed: int = 0) -> tuple[Steerer, dict]:
    """A steerer fitted on a ``1 - holdout`` share of the photos, scored on the rest."""
    photos = [v for v in per_photo if len(v)]
    if len(photos) < 2:
        raise UserError("fitting a steerer needs points from at least 2 photos")
    order = np.random.default_rng(seed).permutation(len(photos))
    n_test = min(len(photos) - 1, max(1, round(holdout * len(photos))))
    test = np.concatenate([photos[i] for i in order[:n_test]])
    train = np.concatenate([photos[i] for i in order[n_test:]])
    if len(train) < 2 * train.shape[2]:
        raise UserError(f"{len(train)} points are too few to fit a {train.shape[2]}-dimensional "
                        "steerer; give more photos")
    mats = fit_matrices(train, method, shape)
    order = len(mats)
    s_n = np.linalg.matrix_power(mats[1].astype(np.float64), order)
    report = {"method": method, "shape": shape, "photos_fit": len(photos) - n_test,
              "photos_held_out": n_test, "points_fit": int(len(train)), "points_held_out": int(len(test)),
              "turns_deg": [round(360 * k / order) for k in range(1, order)],
              "cosine_unsteered": cosines(test, None), "cosine_steered": cosines(test, mats),
              "cosine_steered_fit_points": cosines(train, mats),
              "first_step_to_the_order_max_deviation_from_identity":
                  round(float(np.abs(s_n - np.eye(len(s_n))).max()), 4)}
    return Steerer(mats, features, {"fit": report}), report
