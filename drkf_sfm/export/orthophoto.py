"""``orthophoto.tif``: every registered photo projected onto the surface model, as a
Cloud-Optimized GeoTIFF (RGB + alpha, tiled, overviews) in the map CRS.

Each output pixel's ground point (map x, y and the surface's height) is projected into the
photos that may see it with their own camera model (distortion included, pycolmap's
``img_from_cam``). A photo scores ``cos(view angle from nadir) * (1 - 0.5 r^2)`` there (``r``:
distance from its image centre, 1 at a corner): the most direct, most central view. The pixel
takes the best photo, blended over the photos within ``BLEND`` of its score, so seams run
where two photos see the ground equally well and are feathered across. Each photo's brightness
is scaled so that, where it overlaps the others, it matches them (one gain per photo, the
median ratio of the overlaps' means, from a coarse pass). Work goes tile by tile
(``TILE`` px), so memory does not grow with the survey; the photos are read through a small
cache.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..errors import NotBuildable
from ..grid import interp_matrix, upsample
from .dsm import Surface, footprints
from .survey import Survey

logger = logging.getLogger(__name__)

NAME = "orthophoto.tif"
TILE = 512
STEP = 4              # projections computed every STEP-th pixel of a tile, interpolated between
BLEND = 0.04          # photos within this score of the best are blended
PHOTO_CACHE = 12
GAIN_RANGE = (0.7, 1.4)


def survey_gsd(survey: Survey, ground_z: float) -> float:
    """The photos' median ground sample distance (m): height above the ground / focal (px)."""
    rec = survey.rec
    vals = [(im.projection_center()[2] - ground_z) / rec.cameras[im.camera_id].mean_focal_length()
            for im in rec.images.values() if im.has_pose]
    vals = [v for v in vals if v > 0]
    if not vals:
        raise NotBuildable("no camera is above the ground")
    return float(np.median(vals))


class _Photos:
    """Photos as BGR float32, read on demand, a few kept."""

    def __init__(self, image_dir: Path):
        self.image_dir, self.items = image_dir, OrderedDict()

    def get(self, name: str) -> np.ndarray | None:
        if name not in self.items:
            img = cv2.imread(str(self.image_dir / name), cv2.IMREAD_COLOR)
            self.items[name] = None if img is None else img
            if len(self.items) > PHOTO_CACHE:
                self.items.popitem(last=False)
        self.items.move_to_end(name)
        return self.items[name]


class _ToModel:
    """Map x, y, z -> the model's ENU frame: an affine fit of the exact (pyproj) transform on
    the survey's box, checked to stay within a millimetre (else the exact one is used)."""

    def __init__(self, survey: Survey, bounds: tuple[float, float, float, float], zr: tuple[float, float]):
        self.frame = survey.frame
        w, s, e, n = bounds
        g = np.stack(np.meshgrid(np.linspace(w, e, 9), np.linspace(s, n, 9), np.linspace(*zr, 3)), -1).reshape(-1, 3)
        enu = self.exact(g)
        a = np.c_[g - g.mean(0), np.ones(len(g))]
        self.centre = g.mean(0)
        self.coef, *_ = np.linalg.lstsq(a, enu, rcond=None)
        self.affine = np.abs(a @ self.coef - enu).max() < 1e-3

    def exact(self, xyz: np.ndarray) -> np.ndarray:
        return self.frame.lla_to_enu(self.frame.map_to_lla(xyz))

    def __call__(self, xyz: np.ndarray) -> np.ndarray:
        if not self.affine:
            return self.exact(xyz)
        return (xyz - self.centre) @ self.coef[:3] + self.coef[3]


def _project(survey: Survey, name: str, enu: np.ndarray, up=None):
    """(pixel u, v (COLMAP convention) and score) of ENU points in photo ``name``; the score
    is -inf where the photo does not see them. ``up``: (rows, cols) interpolation matrices
    when ``enu`` is the coarse grid of a tile (``grid.interp_matrix``); the result is then the
    tile's full grid, the projection being smooth between the samples."""
    im = survey.rec.find_image_with_name(name)
    cam = survey.rec.cameras[im.camera_id]
    pose = im.cam_from_world()
    pc = enu @ pose.rotation.matrix().T + pose.translation
    front = pc[:, 2] > 1e-6
    uv = np.full((len(enu), 2), -1e6)  # far outside: interpolates to outside, never NaN
    if front.any():
        uv[front] = cam.img_from_cam(pc[front])
    ray = enu - im.projection_center()
    cos_nadir = -ray[:, 2] / np.maximum(np.linalg.norm(ray, axis=1), 1e-9)
    if up is not None:
        rows, cols = up
        shape = (rows.shape[1], cols.shape[1])
        u, v, cos_nadir, front = (upsample(x.reshape(shape), rows, cols).ravel()
                                  for x in (uv[:, 0], uv[:, 1], cos_nadir, front.astype(np.float32)))
        uv, front = np.stack([u, v], 1).astype(np.float64), front > 0.999
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height)
    half = 0.5 * np.hypot(cam.width, cam.height)
    r2 = ((uv[:, 0] - cam.width / 2) ** 2 + (uv[:, 1] - cam.height / 2) ** 2) / half ** 2
    score = np.where(inside, cos_nadir * (1 - 0.5 * r2), -np.inf)
    return uv, score


def _render(survey: Survey, photos: _Photos, names: list[str], enu: np.ndarray, shape,
            gains: dict[str, float] | None, up=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """(BGR float (h, w, 3), alpha weight sum (h, w), {photo: (mean BGR where it won, pixels)})
    of the ground points ``enu`` (the tile's coarse grid with ``up``, see ``_project``)."""
    h, w = shape
    projected = {}
    best = np.full(h * w, -np.inf)
    for name in names:
        uv, score = _project(survey, name, enu, up)
        if np.isfinite(score).any():
            projected[name] = (uv, score)
            np.maximum(best, score, out=best)
    colour = np.zeros((h * w, 3), np.float32)
    total = np.zeros(h * w, np.float32)
    won = {}
    for name, (uv, score) in projected.items():
        with np.errstate(invalid="ignore"):  # -inf - -inf where no photo sees the ground
            wgt = np.where(np.isfinite(score), np.clip(1 - (best - score) / BLEND, 0, 1), 0)
        wgt = wgt.astype(np.float32)
        if not wgt.any():
            continue
        img = photos.get(name)
        if img is None:
            continue
        mx = (uv[:, 0] - 0.5).astype(np.float32).reshape(h, w)
        my = (uv[:, 1] - 0.5).astype(np.float32).reshape(h, w)
        sample = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        sample = sample.reshape(-1, 3).astype(np.float32) * (gains or {}).get(name, 1.0)
        colour += wgt[:, None] * sample
        total += wgt
        top = score == best
        if top.any():
            won[name] = (sample[top].mean(0), int(top.sum()))
    with np.errstate(invalid="ignore", divide="ignore"):
        colour = colour / total[:, None]
    return colour.reshape(h, w, 3), total.reshape(h, w), won


def exposure_gains(survey: Survey, surface: Surface, photos: _Photos, names: list[str],
                   to_model: _ToModel) -> dict[str, float]:
    """One brightness gain per photo: the median over its overlaps of (the neighbour's mean /
    its own mean) on a coarse grid of the ground both see."""
    h, w = surface.shape
    rows, cols = np.nonzero(surface.valid)
    if len(rows) == 0:
        return {}
    xy = np.c_[surface.x0 + (cols + 0.5) * surface.cell, surface.y0 - (rows + 0.5) * surface.cell]
    enu = to_model(np.c_[xy, surface.z[rows, cols]])
    luma = {}
    for name in names:
        uv, score = _project(survey, name, enu)
        img = photos.get(name)
        ok = np.isfinite(score)
        if img is None or ok.sum() < 20:
            continue
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)
        v = cv2.remap(gray, (uv[ok, 0] - 0.5).astype(np.float32)[None], (uv[ok, 1] - 0.5).astype(np.float32)[None],
                      cv2.INTER_LINEAR)[0]
        val = np.full(len(enu), np.nan, np.float32)
        val[ok] = v
        luma[name] = val
    gains = {}
    for name, own in luma.items():
        ratios = []
        for other, theirs in luma.items():
            both = np.isfinite(own) & np.isfinite(theirs)
            if other != name and both.sum() >= 20 and own[both].mean() > 1:
                ratios.append(theirs[both].mean() / own[both].mean())
        g = float(np.median(ratios)) if ratios else 1.0
        gains[name] = float(np.clip(np.sqrt(g), *GAIN_RANGE))  # halfway: both sides move
    return gains


def write(survey: Survey, surface: Surface, path: Path, gsd: float | None = None,
          progress: bool = True) -> tuple[Path, dict]:
    """Write the orthophoto at ``gsd`` (map units; default the photos' own); returns it and
    what it was made of (gsd, size, photos used, the pixels each photo gave)."""
    import rasterio
    from rasterio.shutil import copy as rio_copy
    from rasterio.windows import Window

    from .. import atomic

    pts_z = surface.z[surface.valid]
    ground_z_enu = float(np.median([p.xyz[2] for p in survey.rec.points3D.values()]))
    gsd = float(gsd or survey_gsd(survey, ground_z_enu))
    west, south, east, north = surface.bounds()
    width, height = int(np.ceil((east - west) / gsd)), int(np.ceil((north - south) / gsd))
    to_model = _ToModel(survey, (west, south, east, north), (float(pts_z.min()), float(pts_z.max())))
    prints = footprints(survey, ground_z_enu)
    boxes = {n: (q[:, 0].min(), q[:, 1].min(), q[:, 0].max(), q[:, 1].max()) for n, q in prints.items()}
    photos = _Photos(survey.image_dir)
    gains = exposure_gains(survey, surface, photos, list(prints), to_model)
    used: dict[str, int] = {}
    tiles = [(r, c) for r in range(0, height, TILE) for c in range(0, width, TILE)]
    from rasterio.transform import from_origin

    transform = from_origin(west, north, gsd, gsd)
    with atomic.atomic_path(path, ".tif") as final:
        tmp = final.with_name(final.name + ".tiles.tif")
        try:
            with rasterio.open(tmp, "w", driver="GTiff", width=width, height=height, count=4,
                               dtype="uint8", crs=surface.crs.to_wkt(), transform=transform,
                               tiled=True, blockxsize=TILE, blockysize=TILE, compress="deflate",
                               photometric="RGB", alpha="YES") as dst:
                for r, c in tqdm(tiles, desc="[ortho] tiles", unit="tile", disable=not progress):
                    h, w = min(TILE, height - r), min(TILE, width - c)
                    xs = west + (c + np.arange(w) + 0.5) * gsd
                    ys = north - (r + np.arange(h) + 0.5) * gsd
                    gx, gy = np.meshgrid(xs, ys)
                    gz = surface.height_at(gx, gy)
                    rows, cols = interp_matrix(h, STEP), interp_matrix(w, STEP)
                    cxs = west + (c + np.arange(cols.shape[1]) * STEP + 0.5) * gsd
                    cys = north - (r + np.arange(rows.shape[1]) * STEP + 0.5) * gsd
                    cx, cy = np.meshgrid(cxs, cys)
                    cz = surface.height_at(cx, cy)
                    cz = np.where(np.isfinite(cz), cz, np.nanmedian(gz) if np.isfinite(gz).any() else 0.0)
                    tile_box = (xs[0], ys[-1], xs[-1], ys[0])
                    names = [n for n, b in boxes.items() if b[0] <= tile_box[2] and b[2] >= tile_box[0]
                             and b[1] <= tile_box[3] and b[3] >= tile_box[1]]
                    rgba = np.zeros((4, h, w), np.uint8)
                    ground = np.isfinite(gz)
                    if names and ground.any():
                        xyz = np.c_[cx.ravel(), cy.ravel(), cz.ravel()]
                        bgr, total, won = _render(survey, photos, names, to_model(xyz), (h, w), gains,
                                                  (rows, cols))
                        seen = ground & (total > 0)
                        rgb = np.clip(np.nan_to_num(bgr[..., ::-1]), 0, 255).astype(np.uint8)
                        rgba[:3] = np.where(seen, rgb.transpose(2, 0, 1), 0)
                        rgba[3] = np.where(seen, 255, 0)
                        for n, (_, k) in won.items():
                            used[n] = used.get(n, 0) + k
                    dst.write(rgba, window=Window(c, r, w, h))
            rio_copy(tmp, final, driver="COG", compress="deflate", blocksize=TILE,
                     overview_resampling="average")
        finally:
            tmp.unlink(missing_ok=True)
    info = {"gsd_m": round(gsd, 4), "width": width, "height": height,
            "photos_used": len(used), "pixels_per_photo": dict(sorted(used.items())),
            "exposure_gains": {n: round(g, 3) for n, g in sorted(gains.items())}}
    logger.info("[ortho] %d x %d px at %.3f m from %d photos -> %s", width, height, gsd, len(used), path)
    return path, info
