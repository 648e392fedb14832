"""The simulated ground: a gently varying height field with a texture draped over it.

Everything is a pure function of world ENU coordinates (metres), so every photo of the same
spot sees the same pixels. The texture is an aperiodic mosaic: two layers of square cells,
each cell showing one tile of a small bank (cut from survey photos, or procedural) in one of
eight dihedral orientations picked by a hash of the cell index; the second layer is rotated
and at another cell size, so no two places look alike even though the bank is small. The
bank lives in one padded atlas image so that sampling is a single ``cv2.remap`` per layer.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..errors import UserError

logger = logging.getLogger(__name__)

TILE = 256          # texels per tile side
PAD = 2             # replicated border per tile in the atlas, so bilinear never bleeds
_MIX = 0.55         # weight of layer A in the blend (B gets the rest)
_B_ANGLE = np.radians(31.0)
_B_SCALE = 0.618    # layer B's cell size relative to A's (irrational ratio: no common period)


# ---------------------------------------------------------------- height field

@dataclass(frozen=True)
class Terrain:
    """z(x, y) = sum of a few long-wavelength sinusoids (metres, ENU)."""

    amplitude: np.ndarray   # (K,) metres
    wavevector: np.ndarray  # (K, 2) radians per metre
    phase: np.ndarray       # (K,)

    @classmethod
    def random(cls, rng: np.random.Generator, relief_m: float, scale_m: float,
               terms: int = 5) -> "Terrain":
        """Relief of about ``relief_m`` (peak to trough scale) over wavelengths of
        ``scale_m`` to 4 x ``scale_m``: rolling ground, slopes well under 1 for sane values."""
        wavelength = scale_m * rng.uniform(1.0, 4.0, terms)
        angle = rng.uniform(0, 2 * np.pi, terms)
        k = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)
        amp = rng.uniform(0.5, 1.0, terms)
        amp *= 0.5 * relief_m / max(amp.sum(), 1e-9)
        return cls(amp, k, rng.uniform(0, 2 * np.pi, terms))

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = np.zeros(np.shape(x), np.float64)
        for a, (kx, ky), p in zip(self.amplitude, self.wavevector, self.phase):
            z += a * np.sin(kx * x + ky * y + p)
        return z

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gx = np.zeros(np.shape(x), np.float64)
        gy = np.zeros(np.shape(x), np.float64)
        for a, (kx, ky), p in zip(self.amplitude, self.wavevector, self.phase):
            c = a * np.cos(kx * x + ky * y + p)
            gx += kx * c
            gy += ky * c
        return gx, gy

    def intersect(self, origin: np.ndarray, rays: np.ndarray, iterations: int = 8
                  ) -> np.ndarray:
        """Ground point (N, 3) hit by rays (N, 3) (pointing down) from ``origin`` (3,).

        Fixed-point iteration on the ray parameter, t = (z0 - h(x, y)) / -dz, which contracts
        while |slope| x tan(ray angle) < 1: true for gentle relief and views within ~60 deg
        of nadir. Rays that do not point down get NaN.
        """
        dz = rays[:, 2]
        down = dz < -1e-6
        t = np.where(down, (origin[2] - 0.0) / np.where(down, -dz, 1.0), np.nan)
        for _ in range(iterations):
            x = origin[0] + t * rays[:, 0]
            y = origin[1] + t * rays[:, 1]
            t = (origin[2] - self.height(x, y)) / np.where(down, -dz, 1.0)
        t = np.where(down & (t > 0), t, np.nan)
        return origin[None, :] + t[:, None] * rays

    def shading(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Lambertian factor (around 1) for a fixed sun: makes relief visible in the photos,
        view-independent so every photo agrees."""
        gx, gy = self.gradient(x, y)
        sun = np.array([0.45, 0.35, 0.82])
        sun /= np.linalg.norm(sun)
        n = np.stack([-gx, -gy, np.ones_like(gx)], -1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        return 0.35 + 0.65 * (n @ sun) / sun[2]

    def to_json(self) -> dict:
        return {"amplitude_m": self.amplitude.tolist(), "wavevector_rad_per_m":
                self.wavevector.tolist(), "phase_rad": self.phase.tolist()}


# ---------------------------------------------------------------- texture

def _splitmix(v: np.ndarray) -> np.ndarray:
    """A 64-bit integer hash (splitmix64 finaliser), vectorised."""
    v = v.astype(np.uint64)
    with np.errstate(over="ignore"):
        v = (v ^ (v >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        v = (v ^ (v >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return v ^ (v >> np.uint64(31))


def _cell_hash(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    with np.errstate(over="ignore"):
        key = (ix.astype(np.int64).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) \
            ^ (iy.astype(np.int64).astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)) \
            ^ np.uint64(salt & 0xFFFFFFFFFFFFFFFF)
    return _splitmix(key)


def procedural_tiles(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    """Tiles of fields, plots and blobs (BGR uint8): corners and blobs for any detector,
    with no data needed (tests, or no survey photos on this machine)."""
    tiles = []
    for _ in range(count):
        base = rng.integers(60, 190, 3)
        img = np.empty((TILE, TILE, 3), np.uint8)
        img[:] = base
        for _ in range(int(rng.integers(10, 22))):
            c = [int(v) for v in rng.integers(0, 256, 3)]
            x0, y0 = (int(v) for v in rng.integers(-40, TILE, 2))
            w, h = (int(v) for v in rng.integers(12, 110, 2))
            if rng.random() < 0.6:
                cv2.rectangle(img, (x0, y0), (x0 + w, y0 + h), c, -1)
            else:
                cv2.ellipse(img, (x0, y0), (w // 2, h // 2), float(rng.uniform(0, 180)),
                            0, 360, c, -1)
        noise = rng.normal(0, 12, (TILE // 4, TILE // 4, 1))
        noise = cv2.resize(noise, (TILE, TILE), interpolation=cv2.INTER_CUBIC)[..., None]
        img = np.clip(img + noise + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
        tiles.append(cv2.GaussianBlur(img, (3, 3), 0.8))
    return tiles


def crop_row_tiles(rng: np.random.Generator, count: int, period_px: int = 16) -> list[np.ndarray]:
    """Tiles of crop rows (BGR uint8): parallel rows of one period and direction in every
    tile, so the field repeats itself, with weak noise and a few gaps; the texture that makes
    real farmland surveys match the wrong row."""
    tiles = []
    y = np.arange(TILE, dtype=np.float32)[:, None]
    for _ in range(count):
        soil = rng.integers(80, 130, 3) + np.array([-20, 0, 20])     # BGR: brown
        crop = rng.integers(20, 50, 3) + np.array([0, 80, 10])      # green rows
        phase = rng.uniform(0, 2 * np.pi)
        rows = 0.5 + 0.5 * np.sin(2 * np.pi * y / period_px + phase)        # across the rows
        rows = np.repeat(rows, TILE, axis=1)[..., None]
        img = soil + (crop - soil) * rows
        noise = rng.normal(0, 5, (TILE // 8, TILE // 8, 1))
        noise = cv2.resize(noise, (TILE, TILE), interpolation=cv2.INTER_CUBIC)[..., None]
        img = img + noise + rng.normal(0, 4, img.shape)
        for _ in range(int(rng.integers(0, 3))):  # a few bare patches
            cx, cy = (int(v) for v in rng.integers(0, TILE, 2))
            cv2.circle(img, (cx, cy), int(rng.integers(4, 14)), [float(v) for v in soil], -1)
        tiles.append(cv2.GaussianBlur(np.clip(img, 0, 255).astype(np.uint8), (3, 3), 0.8))
    return tiles


def snow_tiles(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    """Tiles of fresh snow (BGR uint8): one cold white with a drift of shading below a grey
    level, less contrast than a camera's own noise, so nothing repeats from photo to photo;
    the ground that real surveys fail on."""
    tiles = []
    for _ in range(count):
        drift = rng.normal(0, 0.6, (TILE // 32, TILE // 32, 1))
        drift = cv2.resize(drift, (TILE, TILE), interpolation=cv2.INTER_CUBIC)[..., None]
        img = np.array([244.0, 241.0, 238.0]) + drift
        tiles.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    return tiles


def park_tiles(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    """Tiles of a park in autumn (BGR uint8): mown grass (low contrast, fine; few corners),
    parking lots of painted stall lines (one pattern repeated stall after stall and lot after
    lot) and clumps of autumn trees; the ground where a held-out survey's matches were weak
    and repetitive at once. At the simulator's texel (0.8 GSD) a stall is 16 texels wide."""
    tiles = []
    for _ in range(count):
        grass = np.array([45.0, 105.0, 70.0]) + rng.normal(0, 6, 3)         # BGR
        patches = rng.normal(0, 5, (TILE // 16, TILE // 16, 1))
        patches = cv2.resize(patches, (TILE, TILE), interpolation=cv2.INTER_CUBIC)[..., None]
        img = grass + patches + rng.normal(0, 3, (TILE, TILE, 3))
        if rng.random() < 0.35:  # a parking lot: asphalt, two rows of stalls and a lane
            x0, y0 = (int(v) for v in rng.integers(0, TILE // 3, 2))
            x1, y1 = x0 + int(rng.integers(TILE // 2, TILE)), y0 + int(rng.integers(80, 120))
            asphalt = float(rng.integers(85, 115))
            img[y0:y1, x0:x1] = asphalt + rng.normal(0, 3, img[y0:y1, x0:x1].shape)
            for row in (y0 + 4, y1 - 36):
                for x in range(x0 + 4, x1 - 2, 16):
                    cv2.rectangle(img, (x, row), (x + 1, row + 32), (225, 225, 225), -1)
        for _ in range(int(rng.integers(0, 5))):  # autumn trees: orange, red, yellow, green
            colour = [(30, 90, 200), (40, 40, 170), (40, 180, 210), (40, 90, 50)][int(rng.integers(4))]
            cx, cy = (int(v) for v in rng.integers(0, TILE, 2))
            r = int(rng.integers(10, 30))
            cv2.circle(img, (cx + 3, cy + 3), r, [float(v) * 0.4 for v in grass], -1)  # shadow
            cv2.circle(img, (cx, cy), r, [float(c) for c in colour], -1)
            cv2.circle(img, (cx - r // 3, cy - r // 3), r // 2, [min(255.0, c * 1.25) for c in colour], -1)
        tiles.append(cv2.GaussianBlur(np.clip(img, 0, 255).astype(np.uint8), (3, 3), 0.8))
    return tiles


# named textures that need no photos: name -> tile maker
NAMED_TEXTURES = {"procedural": procedural_tiles, "rows": crop_row_tiles, "snow": snow_tiles,
                  "park": park_tiles}


def photo_tiles(paths: Sequence[Path], rng: np.random.Generator, count: int) -> list[np.ndarray]:
    """``count`` random TILE x TILE crops (BGR) from photos read at 1/4 or 1/8 size."""
    paths = sorted(Path(p) for p in paths)
    if not paths:
        raise UserError("no texture photos given")
    per = max(1, -(-count // len(paths)))
    tiles: list[np.ndarray] = []
    for p in paths:
        if len(tiles) >= count:
            break
        img = None
        for flag in (cv2.IMREAD_REDUCED_COLOR_8, cv2.IMREAD_REDUCED_COLOR_4, cv2.IMREAD_COLOR):
            img = cv2.imread(str(p), flag)
            if img is not None and min(img.shape[:2]) >= TILE + 8:
                break
        if img is None:
            logger.warning("warning: cannot read texture photo %s", p)
            continue
        if min(img.shape[:2]) < TILE:  # a small given image: enlarge it to one tile at least
            s = TILE / min(img.shape[:2])
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC)
        h, w = img.shape[:2]
        for _ in range(per):
            y, x = int(rng.integers(0, h - TILE + 1)), int(rng.integers(0, w - TILE + 1))
            tiles.append(np.ascontiguousarray(img[y:y + TILE, x:x + TILE]))
    if not tiles:
        raise UserError("none of the texture photos could be read")
    return tiles[:count]


class GroundTexture:
    """Colour of the ground at world (x, y): two blended hash-tiled layers."""

    def __init__(self, tiles: Sequence[np.ndarray], cell_m: float, seed: int):
        self.cell_m, self.seed, self.count = float(cell_m), int(seed), len(tiles)
        side = TILE + 2 * PAD
        self.cols = int(np.ceil(np.sqrt(len(tiles))))
        rows = -(-len(tiles) // self.cols)
        atlas = np.zeros((rows * side, self.cols * side, 3), np.uint8)
        for i, t in enumerate(tiles):
            r, c = divmod(i, self.cols)
            atlas[r * side:(r + 1) * side, c * side:(c + 1) * side] = cv2.copyMakeBorder(
                t, PAD, PAD, PAD, PAD, cv2.BORDER_REPLICATE)
        self.atlas = atlas

    def _layer_maps(self, x: np.ndarray, y: np.ndarray, cell: float, salt: int
                    ) -> tuple[np.ndarray, np.ndarray]:
        fx, fy = x / cell, y / cell  # float64: world coordinates of a 10 km survey
        ix, iy = np.floor(fx), np.floor(fy)
        # texel centres: local coordinate in [0, TILE - 1]; +y (north) is up in the tile
        u = ((fx - ix) * TILE - 0.5).astype(np.float32)
        v = ((iy - fy) * TILE + (TILE - 0.5)).astype(np.float32)
        np.clip(u, 0, TILE - 1, out=u)
        np.clip(v, 0, TILE - 1, out=v)
        ix, iy = ix.astype(np.int64), iy.astype(np.int64)
        # hash the few distinct cells of the bounding box, not every pixel
        x0, y0 = int(ix.min()), int(iy.min())
        gx, gy = np.meshgrid(np.arange(x0, int(ix.max()) + 1), np.arange(y0, int(iy.max()) + 1))
        h = _cell_hash(gx, gy, self.seed * 1000003 + salt)
        tile = (h % np.uint64(self.count)).astype(np.int64)
        variant = ((h >> np.uint64(40)) & np.uint64(7)).astype(np.int64)
        side = TILE + 2 * PAD
        r, c = np.divmod(tile, self.cols)
        cell_id = (iy - y0) * gx.shape[1] + (ix - x0)
        var = variant.ravel().astype(np.uint8)[cell_id]
        swap = (var & 1).astype(bool)
        u, v = np.where(swap, v, u), np.where(swap, u, v)
        flip = (var & 2).astype(bool)
        u[flip] = np.float32(TILE - 1) - u[flip]
        flip = (var & 4).astype(bool)
        v[flip] = np.float32(TILE - 1) - v[flip]
        u += (c.ravel() * side + PAD).astype(np.float32)[cell_id]
        v += (r.ravel() * side + PAD).astype(np.float32)[cell_id]
        return u, v

    def sample(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """BGR float32 colour, shape ``x.shape + (3,)``; x, y any same-shaped arrays."""
        shape = np.shape(x)
        # cv2.remap wants a 2-D map under 32767 a side: images stay as they are, other
        # shapes go through as rows of at most 32000 samples
        if len(shape) == 2 and max(shape) < 32767:
            x2, y2 = np.asarray(x, np.float64), np.asarray(y, np.float64)
        else:
            n = int(np.prod(shape))
            width = min(max(n, 1), 32000)
            pad = (-n) % width
            x2 = np.pad(np.asarray(x, np.float64).ravel(), (0, pad)).reshape(-1, width)
            y2 = np.pad(np.asarray(y, np.float64).ravel(), (0, pad)).reshape(-1, width)
        out = np.zeros(x2.shape + (3,), np.float32)
        ca, sa = np.cos(_B_ANGLE), np.sin(_B_ANGLE)
        layers = ((x2, y2, self.cell_m, 1, _MIX),
                  (ca * x2 + sa * y2 + 17.3, -sa * x2 + ca * y2 - 5.1,
                   self.cell_m * _B_SCALE, 2, 1.0 - _MIX))
        for lx, ly, cell, salt, weight in layers:
            mx, my = self._layer_maps(lx, ly, cell, salt)
            out += weight * cv2.remap(self.atlas, mx, my, cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
        return out.reshape(-1, 3)[:int(np.prod(shape))].reshape(shape + (3,))
