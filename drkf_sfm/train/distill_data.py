"""Training pairs with the stored teacher's targets warped into each view (DRKF v2).

The pairs are ``HomographyPairs``' (same geometry, same photometric changes); each view also
gets the teacher's keypoints (and their descriptors) and score map from the stored scale of the
photo closest to the view's own scale, mapped by the view's homography. So the student learns
``student(H(I)) ~ H(teacher(I))`` without running the teacher (``train.teacher``).

With a ``steerer`` (DRKF v3) the teacher is the peer's upright self, and each view's target
descriptors are steered to the view's own in-plane rotation: ``S_k teacher(I)``, k the steerer
step nearest to the rotation at the view's centre. That is what the peer itself would describe
in the turned view (``teacher(rot_k I) ~ S_k teacher(I)``, the steerer's fit), so the student
learns sharp, rotation-equivariant descriptors that the same steerer matches at any angle.

With ``invariant=True`` (the comparison #35 asks for: v2's rotation-invariant objective on the
same sharp targets) every view's target is instead the steerer's group average
``normalise(mean_k S_k teacher(I))``, the same at every rotation: what MOFA's average of the
peer over the turned copies would give if the steerer were exact, so nothing is left to steer.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from .data import HomographyPairs, photometric
from .teacher import TEACHER_SCALES, TargetStore

MAX_TARGETS = 1024  # teacher keypoints kept per view (the strongest), so batches stack
BORDER = 4


def scale_matrix(s: float) -> np.ndarray:
    """Photo pixels -> pixels of the photo resized by ``s`` (pixel centres at integers)."""
    return np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1.0]])


def local_jacobian(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """The 2x2 Jacobian of the homography ``H`` at the point ``xy``."""
    x, y = xy
    d = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    u, v = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / d, (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / d
    return np.array([[H[0, 0] - u * H[2, 0], H[0, 1] - u * H[2, 1]],
                     [H[1, 0] - v * H[2, 0], H[1, 1] - v * H[2, 1]]]) / d


def local_scale(H: np.ndarray, xy: np.ndarray) -> float:
    """Square root of the Jacobian determinant of ``H`` at ``xy``: the view's zoom there."""
    return math.sqrt(abs(np.linalg.det(local_jacobian(H, xy))))


def local_rotation_deg(H: np.ndarray, xy: np.ndarray) -> float:
    """In-plane rotation of ``H`` at ``xy`` in degrees, counter-clockwise as displayed (image y
    points down; ``np.rot90`` is +90), from the rotation part of the local Jacobian."""
    J = local_jacobian(H, xy)
    return math.degrees(math.atan2(J[0, 1] - J[1, 0], J[0, 0] + J[1, 1])) % 360.0


def turn_step(angle_deg: float, order: int) -> int:
    """The steerer step (of ``order`` per turn) nearest to ``angle_deg``."""
    return int(round(angle_deg / (360.0 / order))) % order


class DistillPairs(HomographyPairs):
    """``(image0, image1, H, mask0, mask1, kp0, desc0, valid0, score0, kp1, desc1, valid1, score1)``.

    ``kp`` (K, 2) teacher keypoints in view pixels (strongest first, ``valid`` marks the real
    ones), ``desc`` (K, D) their teacher descriptors, ``score`` (1, crop, crop) the teacher's
    score map warped into the view (0 outside the photo); last, each view's steerer step
    (``turn0``, ``turn1``; always 0 without a steerer).
    """

    def __init__(self, images: list[np.ndarray], store: TargetStore, scales=TEACHER_SCALES,
                 max_targets: int = MAX_TARGETS, steerer=None, invariant: bool = False, **kwargs):
        super().__init__(images, **kwargs)
        if invariant and steerer is None:
            raise ValueError("invariant targets are the steerer's group average: give a steerer")
        self.store, self.scales, self.max_targets = store, tuple(scales), max_targets
        self.steerer, self.invariant = steerer, invariant
        # mean_k S_k, once: the invariant target is this matrix applied to the teacher's descriptor
        self._group_average = steerer.matrices.mean(0) if invariant else None
        missing = [(i, s) for i, img in enumerate(images) for s in self.scales if not store.has(img, s)]
        if missing:
            raise FileNotFoundError(
                f"{len(missing)} teacher target files are missing in {store.root} (first: photo "
                f"{missing[0][0]}, scale {missing[0][1]}); run pipelines/teacher_targets.py")
        self._cache: dict[tuple[int, float], dict] = {}

    def _targets(self, i: int, s: float) -> dict:
        key = (i, s)
        if key not in self._cache:  # all of them fit in memory (about 6 MB per photo and scale)
            t = self.store.load(self.images[i], s)
            # stored as float16; converted once here, not for every view that warps the map
            t["scores"] = t["scores"].astype(np.float32)
            self._cache[key] = t
        return self._cache[key]

    def _view_targets(self, i: int, H: np.ndarray, mask: np.ndarray):
        centre = np.linalg.inv(H) @ np.array([(self.crop - 1) / 2, (self.crop - 1) / 2, 1.0])
        centre = centre[:2] / centre[2]
        zoom = local_scale(H, centre)
        s = min(self.scales, key=lambda c: abs(math.log(c / zoom)))
        t = self._targets(i, s)
        Hl = H @ np.linalg.inv(scale_matrix(s))  # teacher-level pixels -> view pixels
        kp = t["keypoints"].astype(np.float64)
        q = np.c_[kp, np.ones(len(kp))] @ Hl.T
        q = q[:, :2] / q[:, 2:]
        c = self.crop
        inside = (q[:, 0] >= BORDER) & (q[:, 1] >= BORDER) & (q[:, 0] < c - 1 - BORDER) & (q[:, 1] < c - 1 - BORDER)
        qi = np.clip(np.round(q).astype(int), 0, c - 1)
        keep = np.flatnonzero(inside & mask[qi[:, 1], qi[:, 0]])[: self.max_targets]  # stored strongest first
        k = len(keep)
        kp_out = np.zeros((self.max_targets, 2), np.float32)
        desc = np.zeros((self.max_targets, t["descriptors"].shape[1]), np.float32)
        valid = np.zeros(self.max_targets, bool)
        kp_out[:k], desc[:k], valid[:k] = q[keep], t["descriptors"][keep], True
        turn = 0
        if self.invariant:
            mean = desc[:k] @ self._group_average.T
            desc[:k] = mean / np.linalg.norm(mean, axis=1, keepdims=True).clip(1e-8)
        elif self.steerer is not None:
            turn = turn_step(local_rotation_deg(H, centre), self.steerer.order)
            if turn:
                steered = desc[:k] @ self.steerer.matrices[turn].T
                desc[:k] = steered / np.linalg.norm(steered, axis=1, keepdims=True).clip(1e-8)
        score = cv2.warpPerspective(t["scores"], Hl, (c, c), flags=cv2.INTER_LINEAR)
        return kp_out, desc, valid, score * mask, turn

    def __getitem__(self, index: int):
        rng, i, H0, H1 = self.geometry(index)
        views, masks, targets = [], [], []
        for H in (H0, H1):
            clean, mask = self.render(self.images[i], H)
            views.append(photometric(clean, rng))
            masks.append(mask)
            targets.append(self._view_targets(i, H, mask))
        H01 = H1 @ np.linalg.inv(H0)
        t = torch.from_numpy
        out = [t(views[0])[None], t(views[1])[None], t(H01 / H01[2, 2]).float(),
               t(masks[0])[None], t(masks[1])[None]]
        for kp, desc, valid, score, _ in targets:
            out += [t(kp), t(desc), t(valid), t(score)[None]]
        out += [torch.tensor(targets[0][4]), torch.tensor(targets[1][4])]
        return tuple(out)
