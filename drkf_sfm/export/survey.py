"""Everything the exports need, read back from a ``reconstruct`` output folder.

The exports are made from what is on disk only (model, report.json, database.db, features.h5
and the photos' EXIF), so ``drkf-sfm export OUT`` on an old folder gives what the run itself
would have written. Per photo we also work out *why* it was not registered, from the stage
where it dropped out.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..errors import UserError
from ..sfm import exif, georef
from .crs import LLA, Frame

logger = logging.getLogger(__name__)

# COLMAP's mapper ignores image pairs with fewer verified matches (IncrementalPipelineOptions
# min_num_matches, default 15): a photo below it on every pair cannot be registered.
MIN_NUM_MATCHES = 15


@dataclass
class Photo:
    """One photo of the survey and what became of it."""

    name: str
    registered: bool = False
    why: str = ""                        # why not registered ("" when registered)
    gps: LLA | None = None               # EXIF lat, lon, alt (alt filled if missing)
    gps_alt_known: bool = True           # False: EXIF had no altitude, gps[2] is filled
    centre_enu: np.ndarray | None = None  # camera centre in the model's ENU frame (m)
    centre_lla: LLA | None = None        # ... in WGS84 (lat, lon, ellipsoidal height)
    gps_enu: np.ndarray | None = None    # ``gps`` in the model's ENU frame (geo-registered only)
    residual_h: float | None = None      # horizontal / vertical distance to GPS (m)
    residual_v: float | None = None
    keypoints: int | None = None
    verified_pairs: int = 0              # pairs with >= 1 geometrically verified match
    verified_matches: int = 0            # verified matches summed over those pairs
    best_pair_matches: int = 0           # verified matches of its best pair
    observations: int = 0                # keypoints that are a 3D point of the model


@dataclass
class Survey:
    """A reconstruct output folder, loaded."""

    output_dir: Path
    image_dir: Path | None
    report: dict[str, Any]
    rec: pycolmap.Reconstruction | None
    frame: Frame | None                  # None: not geo-registered
    photos: list[Photo] = field(default_factory=list)
    pairs: list[tuple[str, str, int]] = field(default_factory=list)  # a, b, verified matches

    @property
    def georegistered(self) -> bool:
        return self.frame is not None

    def photo(self, name: str) -> Photo:
        return next(p for p in self.photos if p.name == name)


def _read_report(output_dir: Path) -> dict[str, Any]:
    path = output_dir / "report.json"
    if not path.is_file():
        raise UserError(f"{output_dir} has no report.json: is it the --output folder of a "
                        "finished 'drkf-sfm reconstruct'?")
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise UserError(f"{path} is not valid JSON ({e}); re-run 'drkf-sfm reconstruct'") from None


def _read_model(model_dir: Path) -> pycolmap.Reconstruction | None:
    if not (model_dir / "images.bin").is_file() and not (model_dir / "images.txt").is_file():
        return None
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except (ValueError, RuntimeError) as e:
        raise UserError(f"cannot read the model in {model_dir}: {e}") from None


def _database_stats(db_path: Path) -> tuple[dict[str, int], list[tuple[str, str, int]]]:
    """Keypoints per image and verified (inlier) matches per pair, from database.db."""
    if not db_path.is_file():
        return {}, []
    with pycolmap.Database.open(str(db_path)) as db:
        images = {im.image_id: im.name for im in db.read_all_images()}
        keypoints = {name: int(db.num_keypoints_for_image(i)) for i, name in images.items()}
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    pairs = []
    for pid, n in zip(pair_ids, inliers):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        if n > 0 and a in images and b in images:
            pairs.append((images[a], images[b], int(n)))
    return keypoints, pairs


def _other_models(output_dir: Path) -> dict[str, str]:
    """Image name -> ``sparse/models/K`` for photos registered in a model that was not kept."""
    out: dict[str, str] = {}
    work = output_dir / "sparse" / "models"
    for d in sorted(work.iterdir()) if work.is_dir() else []:
        rec = _read_model(d) if d.is_dir() else None
        for im in rec.images.values() if rec is not None else []:
            if im.has_pose:
                out.setdefault(im.name, d.relative_to(output_dir).as_posix())
    return out


def _photo_names(image_dir: Path | None, keypoints: dict[str, int],
                 rec: pycolmap.Reconstruction | None) -> list[str]:
    names = set(keypoints)
    if rec is not None:
        names |= {im.name for im in rec.images.values()}
    if image_dir is not None:
        from ..features.images import list_images
        names.update(list_images(image_dir))  # relative POSIX names, as in the database
    return sorted(names)


def _why(p: Photo, have_features: set[str] | None, in_database: bool,
         other_model: str | None, dropped_m: float | None = None) -> str:
    """The first stage at which the photo dropped out, in words a pilot can act on."""
    if dropped_m is not None:
        return (f"misregistered: placed {dropped_m:,.0f} m from its GPS, so left out (a "
                "repetitive scene, or a GPS glitch: check its position)")
    if have_features is not None and p.name not in have_features:
        return ("no features: the photo could not be read or is too small (or it was added "
                "to the folder after the run)")
    if not in_database:
        return "not in the COLMAP database (left out before mapping)"
    if other_model:
        return (f"registered only in a separate model ({other_model}): its part of the survey "
                "does not connect to the main block (too little overlap?)")
    if p.verified_pairs == 0:
        return ("no verified matches with any other photo (no overlap, motion blur, water or "
                "too little texture)")
    if p.best_pair_matches < MIN_NUM_MATCHES:
        return (f"too few verified matches (best pair {p.best_pair_matches}; the mapper needs "
                f"{MIN_NUM_MATCHES} on one pair)")
    return (f"the mapper could not place it ({p.verified_matches} verified matches over "
            f"{p.verified_pairs} pair(s), too few of them to points of the model)")


def load(output_dir: str | Path, image_dir: str | Path | None = None,
         crs: str | None = None) -> Survey:
    """Load a reconstruct output folder. ``image_dir`` (the photos) gives the EXIF GPS and the
    photos that never reached the database; ``crs`` the map CRS (default: UTM zone)."""
    output_dir = Path(output_dir)
    if not output_dir.is_dir():
        raise UserError(f"the output folder {output_dir} does not exist")
    report = _read_report(output_dir)
    if image_dir is not None:
        image_dir = Path(image_dir)
        if not image_dir.is_dir():
            raise UserError(f"the image folder {image_dir} does not exist")
    rec = _read_model(output_dir / "sparse" / "0")
    geo = report.get("georegistration", {})
    frame = None
    if geo.get("registered") and geo.get("origin"):
        o = geo["origin"]
        frame = Frame.for_origin((o["lat"], o["lon"], o["alt"]), crs)
    keypoints, pairs = _database_stats(output_dir / "database.db")
    have_features = None
    if (output_dir / "features.h5").is_file():
        from ..features import h5io
        have_features = set(h5io.list_names(output_dir / "features.h5"))
    others = _other_models(output_dir)
    per_image = geo.get("per_image", {})

    survey = Survey(output_dir, image_dir, report, rec, frame, pairs=pairs)
    for name in _photo_names(image_dir, keypoints, rec):
        p = Photo(name, keypoints=keypoints.get(name))
        if image_dir is not None and (image_dir / name).is_file():
            p.gps = exif.read_gps(image_dir / name)
            p.gps_alt_known = p.gps is None or p.gps[2] is not None
        im = rec.find_image_with_name(name) if rec is not None else None
        if im is not None and im.has_pose:
            p.registered = True
            p.centre_enu = np.asarray(im.projection_center(), dtype=np.float64)
            p.observations = int(im.num_points3D)
            if frame is not None:
                p.centre_lla = tuple(float(v) for v in frame.enu_to_lla(p.centre_enu)[0])
        if name in per_image:
            p.residual_h = float(per_image[name]["horizontal_m"])
            p.residual_v = float(per_image[name]["vertical_m"])
        survey.photos.append(p)
    # A fix without altitude gets georef's one rule (the median of the others), so positions
    # and residuals here are those geo-registration computed.
    filled = georef.fill_altitudes({p.name: p.gps for p in survey.photos})
    for p in survey.photos:
        p.gps = filled[p.name]
    with_gps = [p for p in survey.photos if p.gps is not None]
    if frame is not None and with_gps:
        for p, e in zip(with_gps, frame.lla_to_enu(np.array([p.gps for p in with_gps]))):
            p.gps_enu = e
    by_name = {p.name: p for p in survey.photos}
    for a, b, n in pairs:
        for name in (a, b):
            by_name[name].verified_pairs += 1
            by_name[name].verified_matches += n
            by_name[name].best_pair_matches = max(by_name[name].best_pair_matches, n)
    for p in survey.photos:
        if not p.registered:
            p.why = _why(p, have_features, p.name in keypoints, others.get(p.name),
                         report.get("dropped_far_from_gps", {}).get(p.name))
    if image_dir is None:
        logger.warning("No photo folder given: cameras.geojson/kml have no EXIF GPS positions "
                       "and photos that never reached the database are not listed.")
    return survey


def point_arrays(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """The model's 3D points as arrays: id, xyz (ENU m), rgb (uint8), error (px), track length."""
    pts = rec.points3D
    n = len(pts)
    out = {"id": np.empty(n, np.uint64), "xyz": np.empty((n, 3), np.float64),
           "rgb": np.empty((n, 3), np.uint8), "error": np.empty(n, np.float32),
           "track_length": np.empty(n, np.uint16)}
    for k, (pid, p) in enumerate(pts.items()):
        out["id"][k] = pid
        out["xyz"][k] = p.xyz
        out["rgb"][k] = p.color
        out["error"][k] = p.error
        out["track_length"][k] = min(p.track.length(), np.iinfo(np.uint16).max)
    return out


def focus_box(anchors: np.ndarray, pad_ratio: float = 0.25, min_pad: float = 25.0
              ) -> tuple[np.ndarray, np.ndarray] | None:
    """(lo, hi) in x and y of the cameras and GPS positions ``anchors`` (K, >=2), padded by
    ``pad_ratio`` of their extent (at least ``min_pad``): what a top view should frame.
    A few far, poorly triangulated points would otherwise shrink the survey to a dot."""
    anchors = np.asarray(anchors, np.float64)
    if anchors.size == 0:
        return None
    anchors = anchors.reshape(len(anchors), -1)
    lo, hi = anchors[:, :2].min(0), anchors[:, :2].max(0)
    pad = max(pad_ratio * float((hi - lo).max()), min_pad)
    return lo - pad, hi + pad


def survey_box(survey: Survey) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`focus_box` of the survey's camera centres and GPS positions (ENU)."""
    anchors = [a for p in survey.photos for a in (p.centre_enu, p.gps_enu) if a is not None]
    return focus_box(np.array(anchors).reshape(-1, 3))


def height_mask(xyz: np.ndarray, anchors: np.ndarray, pad_ratio: float = 0.5,
                min_pad: float = 10.0) -> np.ndarray:
    """Mask of the points at plausible heights: within the 1-99 % height range of the points and
    the heights of ``anchors`` (camera centres), padded by ``pad_ratio`` of that range (at least
    ``min_pad``). A 3D view would otherwise frame a few points triangulated far below the
    ground."""
    if not len(xyz):
        return np.ones(0, bool)
    lo, hi = np.percentile(xyz[:, 2], [1, 99])
    if len(anchors):
        lo, hi = min(lo, float(np.min(anchors[:, 2]))), max(hi, float(np.max(anchors[:, 2])))
    pad = max(pad_ratio * (hi - lo), min_pad)
    return (xyz[:, 2] >= lo - pad) & (xyz[:, 2] <= hi + pad)


def in_box(xyz: np.ndarray, box: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """Mask of the points whose x, y fall in ``box`` (all of them without a box)."""
    if box is None or not len(xyz):
        return np.ones(len(xyz), bool)
    lo, hi = box
    return np.all((xyz[:, :2] >= lo) & (xyz[:, :2] <= hi), axis=1)


def diagnosis(survey: Survey) -> str:
    """One line a pilot can act on: how many photos registered, and why the others did not,
    grouped by the stage where they dropped out."""
    left = [p for p in survey.photos if not p.registered]
    line = f"{len(survey.photos) - len(left)} of {len(survey.photos)} photos registered"
    if not left:
        return line
    groups: dict[str, int] = {}
    for p in left:
        key = p.why.split(" (")[0].split(":")[0]
        groups[key] = groups.get(key, 0) + 1
    parts = [f"{n} {key[0].lower() + key[1:]}" for key, n in sorted(groups.items(), key=lambda kv: -kv[1])]
    return f"{line}; not registered: " + "; ".join(parts) + " (each photo's reason: report.json, report.html)"
