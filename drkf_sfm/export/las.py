"""The sparse point cloud as LAS 1.4 (LAZ when a compressor is installed), georeferenced.

Point format 7 (x, y, z, RGB, GPS time) in the map CRS, with the CRS written as an OGC WKT
(version 1, what the LAS 1.4 specification names and what PDAL, QGIS, CloudCompare and
LAStools all read) and three extra-bytes fields that those tools show as scalar fields:
``reprojection_error`` (mean over the track, pixels), ``track_length`` (photos seeing the
point) and ``point3d_id`` (the point's id in the COLMAP model, to go back to it).
"""

from __future__ import annotations

import logging
from pathlib import Path

import laspy
import numpy as np
from pyproj.enums import WktVersion

from .. import atomic
from .crs import Frame
from .survey import Survey, point_arrays

logger = logging.getLogger(__name__)

LAS_NAME, LAZ_NAME = "points.las", "points.laz"
POINT_FORMAT = 7
EXTRA_DIMS = (("reprojection_error", "f4", "mean reprojection error (px)"),
              ("track_length", "u2", "photos that see the point"),
              ("point3d_id", "u8", "point id in the COLMAP model"))


def laz_available() -> bool:
    """True when laspy has a LAZ backend (lazrs or laszip); LAZ is optional, LAS always works."""
    try:
        return bool(laspy.LazBackend.detect_available())
    except Exception:  # a broken optional backend must not stop the LAS export
        return False


def _scales(frame: Frame) -> np.ndarray:
    # LAS stores int32 counts of `scale`: 1 mm in a metric or feet CRS (far below the sparse
    # points' own accuracy), 1e-8 degree (~1 mm) in a geographic one; z is always linear.
    xy = 1e-8 if frame.crs.is_geographic else 0.001
    return np.array([xy, xy, 0.001])


def build(survey: Survey) -> laspy.LasData:
    """The LasData of the survey's model in its map CRS (needs a geo-registered model)."""
    if survey.rec is None or survey.frame is None:
        raise ValueError("a LAS export needs a geo-registered model")
    frame = survey.frame
    pts = point_arrays(survey.rec)
    xyz = frame.enu_to_map(pts["xyz"]) if len(pts["xyz"]) else np.zeros((0, 3))

    header = laspy.LasHeader(point_format=POINT_FORMAT, version="1.4")
    header.add_extra_dims([laspy.ExtraBytesParams(n, t, description=d)
                           for n, t, d in EXTRA_DIMS])
    header.scales = _scales(frame)
    header.offsets = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
    header.system_identifier = "drkf-sfm structure from motion"
    header.generating_software = "drkf-sfm export"
    # laspy's own add_crs writes WKT2; the LAS 1.4 specification (and older readers) want WKT1.
    header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(
        frame.crs.to_wkt(WktVersion.WKT1_GDAL)))
    header.global_encoding.wkt = True

    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    # 8-bit photo colours -> LAS's 16-bit range (x257 maps 255 to 65535 exactly)
    rgb = pts["rgb"].astype(np.uint16) * 257
    las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    las.reprojection_error = pts["error"]
    las.track_length = pts["track_length"]
    las.point3d_id = pts["id"]
    return las


def write(survey: Survey, compress: bool | None = None) -> Path | None:
    """Write ``points.laz`` (compressor installed) or ``points.las``; None without a
    geo-registered model. The other of the two, left by an earlier export, is removed so
    that a folder never holds two different clouds."""
    if survey.rec is None or survey.frame is None:
        logger.warning("No geo-registered model: no LAS point cloud written.")
        return None
    compress = laz_available() if compress is None else compress
    path = survey.output_dir / (LAZ_NAME if compress else LAS_NAME)
    las = build(survey)
    with atomic.atomic_path(path) as tmp, open(tmp, "wb") as f:
        # a file object: given a path, laspy picks compression from its suffix (ours: .tmp)
        las.write(f, do_compress=compress)
    (survey.output_dir / (LAS_NAME if compress else LAZ_NAME)).unlink(missing_ok=True)
    return path
