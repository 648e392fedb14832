"""``dsm.tif``: a 2.5D digital surface model from the sparse points, in the map CRS.

OpenDroneMap's ``--fast-orthophoto`` shows that a sparse reconstruction is enough for a useful
orthophoto; this is its surface. The grid covers the photos' footprints (their corners cast on
the ground, no farther from the point below the camera than ``MAX_REACH`` times its height:
an oblique photo's far corners reach towards the horizon, where the ground is seen too coarsely
to map) and nothing beyond them. Its cell is about twice the mean spacing of the points
(at least 4 ground pixels of the photos). Each cell with points takes the median height of the
well-measured ones (seen in 3 photos or more, reprojection error at most 2 px); cells that
stand out of their neighbourhood by more than 3 robust sigmas (and 1 m) are outliers; gaps
inside the footprints are filled from the cells around them by normalised Gaussian
convolution at growing scales, then the surface is smoothed at ``SMOOTH_CELLS`` cells. Float32,
nodata ``NODATA`` outside the footprints, the map CRS and transform.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import NotBuildable
from .survey import Survey, point_arrays

logger = logging.getLogger(__name__)

NAME = "dsm.tif"
NODATA = -9999.0
MIN_TRACK = 3
MAX_ERROR_PX = 2.0
SMOOTH_CELLS = 1.5       # Gaussian sigma of the final smoothing, in cells
OUTLIER_SIGMAS = 3.0
OUTLIER_MIN_M = 1.0
# How far from the point below it a photo's footprint reaches, in heights above the ground:
# 1.5 is 56 degrees from nadir, beyond the corners of a 100-degree (diagonal) nadir lens. An
# oblique photo of lewis (about 30 degrees from nadir) cast its far corners kilometres away
# and made a 61,000-tile orthophoto before this limit.
MAX_REACH = 1.5


@dataclass
class Surface:
    """Heights ``z`` (rows north to south) on a grid of ``cell`` map units from ``x0, y0`` (the
    north-west corner of the north-west cell), ``valid`` where it is defined."""

    z: np.ndarray
    valid: np.ndarray
    x0: float
    y0: float
    cell: float
    crs: object
    smoothing_m: float = 0.0
    cells_measured: int = 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.z.shape

    def transform(self, cell: float | None = None):
        from rasterio.transform import from_origin

        return from_origin(self.x0, self.y0, cell or self.cell, cell or self.cell)

    def bounds(self) -> tuple[float, float, float, float]:
        """(west, south, east, north) in map units."""
        h, w = self.shape
        return self.x0, self.y0 - h * self.cell, self.x0 + w * self.cell, self.y0

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear height at map x, y (NaN where undefined)."""
        z = np.where(self.valid, self.z, np.nan).astype(np.float32)
        col = ((x - self.x0) / self.cell - 0.5).astype(np.float32)
        row = ((self.y0 - y) / self.cell - 0.5).astype(np.float32)
        return cv2.remap(z, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=np.nan)


def footprints(survey: Survey, ground_z: float) -> dict[str, np.ndarray]:
    """Each registered photo's corners cast on the plane ``z = ground_z`` (ENU), as (4, 2) map
    x, y, each drawn in to ``MAX_REACH`` heights from the point below the camera; a photo
    whose corner ray misses the ground (a view above the horizon) is left out."""
    out = {}
    rec = survey.rec
    for im in rec.images.values():
        if not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        w, h = cam.width, cam.height
        corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
        rays = cam.cam_from_img(corners)
        rays = np.c_[rays, np.ones(4)]
        pose = im.cam_from_world()
        R = pose.rotation.matrix()
        world = rays @ R  # rows: R^T d
        c = im.projection_center()
        if (world[:, 2] >= -1e-6).any():
            continue
        t = (ground_z - c[2]) / world[:, 2]
        ground = c + t[:, None] * world
        reach = np.linalg.norm(ground[:, :2] - c[:2], axis=1)
        limit = MAX_REACH * max(c[2] - ground_z, 0.0)
        shrink = np.minimum(1.0, limit / np.maximum(reach, 1e-9))
        ground[:, :2] = c[:2] + (ground[:, :2] - c[:2]) * shrink[:, None]
        out[im.name] = survey.frame.enu_to_map(ground)[:, :2]
    return out


def _normalised_blur(values: np.ndarray, weight: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    k = int(2 * round(3 * sigma) + 1)
    num = cv2.GaussianBlur((values * weight).astype(np.float32), (k, k), sigma)
    den = cv2.GaussianBlur(weight.astype(np.float32), (k, k), sigma)
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den, den


def _fill(z: np.ndarray, have: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """``z`` with the cells of ``inside`` that lack a value filled from their surroundings."""
    out = np.where(have, z, 0.0).astype(np.float32)
    done = have.copy()
    sigma = 1.0
    while (inside & ~done).any() and sigma < 4 * max(z.shape):
        est, den = _normalised_blur(np.where(done, out, 0.0), done.astype(np.float32), sigma)
        new = inside & ~done & (den > 1e-3)
        out[new] = est[new]
        done |= new
        sigma *= 2
    return out


def build(survey: Survey, gsd: float) -> Surface:
    """The surface of a geo-registered survey; ``gsd`` is the photos' ground pixel (m)."""
    pts = point_arrays(survey.rec)
    keep = (pts["track_length"] >= MIN_TRACK) & (pts["error"] <= MAX_ERROR_PX)
    if keep.sum() < 10:
        keep = np.ones(len(pts["xyz"]), bool)
    xyz_enu = pts["xyz"][keep]
    if len(xyz_enu) < 3:
        raise NotBuildable("too few 3D points for a surface model")
    ground_z = float(np.median(xyz_enu[:, 2]))
    prints = footprints(survey, ground_z)
    if not prints:
        raise NotBuildable("no photo looks at the ground")
    xyz = survey.frame.enu_to_map(xyz_enu)
    corners = np.concatenate(list(prints.values()))
    west, south = corners.min(0)
    east, north = corners.max(0)
    area = (east - west) * (north - south)
    spacing = np.sqrt(area / len(xyz))
    cell = float(max(4 * gsd, 2 * spacing))
    w, h = int(np.ceil((east - west) / cell)), int(np.ceil((north - south) / cell))
    inside = np.zeros((h, w), np.uint8)
    for quad in prints.values():
        px = np.stack([(quad[:, 0] - west) / cell, (north - quad[:, 1]) / cell], 1)
        cv2.fillConvexPoly(inside, np.round(px * 16).astype(np.int32), 1, shift=4)
    # one cell more around the footprints, so the orthophoto's edge is the photos' own
    inside = cv2.dilate(inside, np.ones((3, 3), np.uint8)).astype(bool)
    col = ((xyz[:, 0] - west) / cell).astype(int)
    row = ((north - xyz[:, 1]) / cell).astype(int)
    ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    idx, zs = row[ok] * w + col[ok], xyz[ok, 2]
    order = np.lexsort((zs, idx))
    idx, zs = idx[order], zs[order]
    cells, start, count = np.unique(idx, return_index=True, return_counts=True)
    z = np.zeros(h * w, np.float32)
    z[cells] = zs[start + count // 2]  # the median (upper for even counts)
    have = np.zeros(h * w, bool)
    have[cells] = True
    z, have = z.reshape(h, w), have.reshape(h, w) & inside
    # outliers against a surface filled and smoothed from all the cells
    coarse = _fill(z, have, np.ones_like(have))
    coarse, _ = _normalised_blur(coarse, np.ones_like(coarse), 2.0)
    r = (z - coarse)[have]
    sigma = 1.4826 * np.median(np.abs(r - np.median(r))) if len(r) else 0.0
    bad = have & (np.abs(z - coarse) > max(OUTLIER_SIGMAS * sigma, OUTLIER_MIN_M))
    have &= ~bad
    filled = _fill(z, have, inside)
    smooth, _ = _normalised_blur(filled, inside.astype(np.float32), SMOOTH_CELLS)
    surface = np.where(inside, smooth, NODATA).astype(np.float32)
    logger.info("[dsm] %d x %d cells of %.2f m, %d with points (%d outliers dropped), smoothed "
                "at %.1f m", w, h, cell, int(have.sum()), int(bad.sum()), SMOOTH_CELLS * cell)
    return Surface(surface, inside, float(west), float(north), cell, survey.frame.crs,
                   SMOOTH_CELLS * cell, int(have.sum()))


def write(surface: Surface, path: Path) -> Path:
    """``dsm.tif``: float32, nodata set, the map CRS and transform, tiled, deflate."""
    import rasterio

    from .. import atomic

    h, w = surface.shape
    with atomic.atomic_path(path, ".tif") as tmp:
        with rasterio.open(tmp, "w", driver="GTiff", width=w, height=h, count=1, dtype="float32",
                           crs=surface.crs.to_wkt(), transform=surface.transform(), nodata=NODATA,
                           tiled=True, blockxsize=256, blockysize=256, compress="deflate") as dst:
            dst.write(surface.z, 1)
            dst.update_tags(smoothing_m=f"{surface.smoothing_m:.2f}",
                            cells_with_points=str(surface.cells_measured))
    return path
