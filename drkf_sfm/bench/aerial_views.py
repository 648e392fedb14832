"""Random homographic and photometric views of a photo: the generator of the ``aerial`` benchmark.

A view is drawn (``sample_view_params``: rotation, log-uniform scale, shear, anisotropy,
perspective, brightness/contrast/gamma, noise, blur), turned into a homography about the image
centre (``view_homography``) and rendered (``render_view``). Everything is a pure function of
its parameters, so a manifest of parameters regenerates the same views.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AerialConfig:
    """Settings of the generated aerial benchmark (all recorded in its manifest)."""

    work_size: int = 800           # source resized so its long side is this many px
    scale_range: tuple[float, float] = (0.6, 1.5)   # log-uniform
    perspective: float = 0.1       # max |p| of the projective row, in half-diagonal units
    shear: float = 0.15            # max |shear| (x and y)
    aspect: float = 0.1            # max |log| anisotropy of the scale
    standard_max_angle: float = 15.0
    canvas_factor: float = 1.5     # canvas sides capped at this times the source long side
    brightness: float = 25.0       # max |additive shift| (grey levels)
    contrast: tuple[float, float] = (0.7, 1.3)
    gamma: tuple[float, float] = (0.7, 1.4)
    noise: float = 6.0             # max Gaussian noise sigma (grey levels)
    blur: float = 1.2              # max Gaussian blur sigma (px); blur on half the views

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


def resize_long_side(img: np.ndarray, long_side: int | None) -> np.ndarray:
    """``img`` scaled (INTER_AREA) so that its long side is ``long_side``; unchanged when None/0."""
    if not long_side:
        return img
    h, w = img.shape[:2]
    s = long_side / max(h, w)
    if abs(s - 1) < 1e-9:
        return img
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)


def sample_view_params(rng: np.random.Generator, split: str, cfg: AerialConfig) -> dict:
    """Random geometric and photometric parameters of one target view."""
    if split == "standard":
        angle = rng.uniform(-cfg.standard_max_angle, cfg.standard_max_angle)
    elif split == "rotated":
        angle = rng.uniform(0.0, 360.0)
    else:
        raise ValueError(f"unknown split {split!r}")
    lo, hi = cfg.scale_range
    return {
        "angle_deg": float(angle),
        "scale": float(math.exp(rng.uniform(math.log(lo), math.log(hi)))),
        "aspect": float(math.exp(rng.uniform(-cfg.aspect, cfg.aspect))),
        "shear": [float(v) for v in rng.uniform(-cfg.shear, cfg.shear, 2)],
        "perspective": [float(v) for v in rng.uniform(-cfg.perspective, cfg.perspective, 2)],
        "brightness": float(rng.uniform(-cfg.brightness, cfg.brightness)),
        "contrast": float(rng.uniform(*cfg.contrast)),
        "gamma": float(math.exp(rng.uniform(math.log(cfg.gamma[0]), math.log(cfg.gamma[1])))),
        "noise_sigma": float(rng.uniform(0.0, cfg.noise)),
        "blur_sigma": float(rng.uniform(0.0, cfg.blur)) if rng.random() < 0.5 else 0.0,
        "noise_seed": int(rng.integers(0, 2**31 - 1)),
    }


def view_homography(params: dict, width: int, height: int, cfg: AerialConfig) -> tuple[np.ndarray, tuple[int, int]]:
    """The homography (source px -> view px) and canvas size (w, h) of a view.

    Built about the image centre in units of the half-diagonal (so the perspective amount means
    the same at any resolution): perspective, then shear/anisotropic scale, then rotation. The
    canvas is the bounding box of the warped image, capped at ``canvas_factor`` times the
    source's long side (centred crop) so a 1.5x-scaled, 45-degree view stays affordable.
    """
    c = np.array([(width - 1) / 2, (height - 1) / 2])
    r = 0.5 * math.hypot(width, height)
    N = np.array([[1 / r, 0, -c[0] / r], [0, 1 / r, -c[1] / r], [0, 0, 1]])
    P = np.eye(3)
    P[2, :2] = params["perspective"]
    sx, sy = params["shear"]
    A = np.array([[1, sx, 0], [sy, 1, 0], [0, 0, 1]])
    s, q = params["scale"], params["aspect"]
    S = np.diag([s * math.sqrt(q), s / math.sqrt(q), 1])
    a = math.radians(params["angle_deg"])
    # y points down, so this is counter-clockwise as displayed, like cv2.getRotationMatrix2D
    R = np.array([[math.cos(a), math.sin(a), 0], [-math.sin(a), math.cos(a), 0], [0, 0, 1]])
    M = np.diag([r, r, 1]) @ R @ S @ A @ P @ N  # centred, in px units, before the canvas shift
    corners = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]])
    hom = np.concatenate([corners, np.ones((4, 1))], 1) @ M.T
    warped = hom[:, :2] / hom[:, 2:3]
    lo, hi = warped.min(0), warped.max(0)
    cap = cfg.canvas_factor * max(width, height)
    size = np.minimum(np.ceil(hi - lo), cap).astype(int)
    # centre the warped bounding box on the canvas (crops both sides evenly when capped)
    shift = (size - 1) / 2 - (lo + hi) / 2
    T = np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1]])
    H = T @ M
    return H / H[2, 2], (int(size[0]), int(size[1]))


def render_view(src: np.ndarray, H: np.ndarray, size: tuple[int, int], params: dict) -> np.ndarray:
    """Warp gray ``src`` with ``H`` onto a ``size`` canvas and apply the photometric changes."""
    # pre-blur for shrinking views so the warp does not alias (the GT is unaffected)
    J = H[:2, :2] / H[2, 2]
    shrink = math.sqrt(abs(np.linalg.det(J)))
    img = src
    if shrink < 0.95:
        sigma = 0.5 * math.sqrt(1 / shrink**2 - 1)
        img = cv2.GaussianBlur(src, (0, 0), sigma)
    warped = cv2.warpPerspective(img, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    valid = cv2.warpPerspective(np.full(src.shape, 255, np.uint8), H, size, flags=cv2.INTER_NEAREST,
                                borderMode=cv2.BORDER_CONSTANT) > 0
    x = warped.astype(np.float32) / 255.0
    x = np.clip(x * params["contrast"] + params["brightness"] / 255.0, 0, 1) ** params["gamma"]
    x = x * 255.0
    if params["blur_sigma"] > 0:
        x = cv2.GaussianBlur(x, (0, 0), params["blur_sigma"])
    if params["noise_sigma"] > 0:
        noise = np.random.default_rng(params["noise_seed"]).normal(0, params["noise_sigma"], x.shape)
        x = x + noise.astype(np.float32)
    x[~valid] = 0  # the canvas outside the photo stays black, as in the rotated HPatches
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def make_view(src: np.ndarray, rng: np.random.Generator, split: str,
              cfg: AerialConfig = AerialConfig()) -> tuple[np.ndarray, np.ndarray, dict]:
    """One random target view of gray ``src``: (image, H source->view, params incl. canvas)."""
    params = sample_view_params(rng, split, cfg)
    H, size = view_homography(params, src.shape[1], src.shape[0], cfg)
    params["canvas"] = list(size)
    return render_view(src, H, size, params), H, params
