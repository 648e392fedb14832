"""``build`` (``drkf-sfm bev-build``): a BEV folder from a GPS-tagged survey.

Reconstructs the survey with GPS priors, geo-registers it, undistorts it to PINHOLE, exports
every registered image's camera and sparse depth, samples the pairs (``sampling``), renders the
synthetic rolls and writes ``bev.json`` (``schema``). Layout of a BEV folder::

    sfm/                 the reconstruction (drkf_sfm.sfm.reconstruct; resumable, reusable)
    undistorted/images/  the photos undistorted to PINHOLE (pycolmap.undistort_images)
    undistorted/sparse/  the same model with PINHOLE cameras
    depth/NAME.npz       sparse depth maps;  synthetic/NAME.png  rolled pictures
    bev.json             ground truth + pairs;  pairs_per_bin.png  histogram

A rolled picture is resampled bilinearly from the undistorted one (``geometry.roll_camera``,
``roll_image``) and written as a lossless gray PNG; its depth map is re-rendered from the same
observed points through the new camera (exactly the rotated map, no resampling).
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import pycolmap

from ...errors import UserError
from ...sfm.database import DEFAULT_CAMERA_MODEL
from .geometry import (inplane_angle_deg, points_of, roll_camera, roll_image, save_depth,
                       sparse_depth, views_from_reconstruction)
from .plots import plot_histogram
from .sampling import (DEFAULT_MIN_COVISIBLE, bin_candidates, bin_index, bin_label,
                       candidate_pairs, num_bins, plan_synthetic, sample_pairs, synthetic_name)
from .schema import BEV_JSON, FORMAT_VERSION, image_entry, write_bev

logger = logging.getLogger(__name__)

HISTOGRAM_PNG = "pairs_per_bin.png"


@dataclass
class BuildOptions:
    """Settings of ``build`` (recorded in ``meta.options``)."""

    gt_features: str = "sift"
    min_dist: float = 20.0
    max_dist: float = 50.0
    bin_deg: float = 10.0
    pairs_per_bin: int = 25
    seed: int = 0
    synthetic_roll: bool = False
    min_covisible: int = DEFAULT_MIN_COVISIBLE
    max_keypoints: int = 4096
    resize_max: int = 1600
    num_neighbors: int = 20
    camera_model: str = DEFAULT_CAMERA_MODEL
    device: str = "auto"


def _sha1(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest() if path.is_file() else ""


def _model_digest(model_dir: Path) -> str:
    return _sha1(model_dir / "images.bin") + _sha1(model_dir / "cameras.bin")


def _undistort(model_dir: Path, image_dir: Path, out_dir: Path) -> pycolmap.Reconstruction:
    """PINHOLE copy of the model and its pictures (skipped when made from the same model)."""
    source = _model_digest(model_dir)
    marker = out_dir / "source.sha1"
    sparse = out_dir / "sparse"
    if marker.is_file() and marker.read_text() == source and (sparse / "images.bin").is_file():
        logger.info("[undistort] already done, skipped")
        return pycolmap.Reconstruction(str(sparse))
    shutil.rmtree(out_dir, ignore_errors=True)
    out_dir.mkdir(parents=True)
    logger.info("[undistort] pictures -> PINHOLE (pycolmap.undistort_images)")
    from ...sfm.database import set_colmap_verbosity
    set_colmap_verbosity(False)
    pycolmap.undistort_images(str(out_dir), str(model_dir), str(image_dir), num_threads=2)
    for junk in ("stereo", "run-colmap-geometric.sh", "run-colmap-photometric.sh"):
        p = out_dir / junk
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    marker.write_text(source)
    return pycolmap.Reconstruction(str(sparse))


def _sfm_georegistration(sfm_dir: Path) -> dict[str, Any]:
    try:
        report = json.loads((sfm_dir / "report.json").read_text())
    except (OSError, ValueError):
        raise UserError(f"{sfm_dir}/report.json is missing or unreadable; the reconstruction "
                        "did not finish") from None
    geo = report.get("georegistration") or {}
    if not geo.get("registered"):
        raise UserError("the reconstruction is not geo-registered "
                        f"({geo.get('reason') or 'no GPS'}): distances would not be metres")
    return geo


def build(image_dir: str | Path, output: str | Path, options: BuildOptions | None = None,
          sfm_dir: str | Path | None = None, reconstruct: Callable[..., Any] | None = None,
          plot: bool = True, overwrite_sfm: bool = False) -> dict[str, Any]:
    """Build a DiverseBEV set from a GPS-tagged survey; returns the bev.json content.

    ``sfm_dir`` (default ``OUTPUT/sfm``) is where the reconstruction is made or resumed; pass an
    existing one to share it between builds; ``overwrite_sfm`` redoes it from scratch (as
    ``reconstruct --overwrite``). ``reconstruct`` replaces ``drkf_sfm.sfm.reconstruct.run``
    (the keyword form of ``reconstruct.main``; tests).
    """
    o = options or BuildOptions()
    num_bins(o.bin_deg)  # validates
    if o.min_dist > o.max_dist:
        raise UserError(f"--min-dist ({o.min_dist}) is larger than --max-dist ({o.max_dist})")
    image_dir, output = Path(image_dir), Path(output)
    if not image_dir.is_dir():
        raise UserError(f"the image folder {image_dir} does not exist")
    output.mkdir(parents=True, exist_ok=True)
    sfm_dir = Path(sfm_dir) if sfm_dir else output / "sfm"
    t0 = time.perf_counter()

    if reconstruct is None:
        from ...sfm.reconstruct import run as reconstruct
    logger.info("[bev] reconstruction with GPS priors (%s features) in %s", o.gt_features, sfm_dir)
    rec = reconstruct(image_dir, sfm_dir, features=o.gt_features, pairs="gps",
                      num_neighbors=o.num_neighbors, max_keypoints=o.max_keypoints,
                      resize_max=o.resize_max, device=o.device, use_priors=True,
                      camera_model=o.camera_model, overwrite=overwrite_sfm)
    if rec is None:
        raise UserError(f"the reconstruction in {sfm_dir} failed; see its report.json")
    geo = _sfm_georegistration(sfm_dir)
    und = _undistort(sfm_dir / "sparse" / "0", image_dir, output / "undistorted")
    views = views_from_reconstruction(und)
    if len(views) < 2:
        raise UserError(f"only {len(views)} registered image(s); need at least 2")

    # real images: camera, undistorted picture, sparse depth
    images: dict[str, dict] = {}
    for name, v in sorted(views.items()):
        depth_rel = f"depth/{name}.npz"  # full name: a.jpg and a.png never collide
        save_depth(output / depth_rel, sparse_depth(v.K, v.R, v.t, v.width, v.height,
                                                    points_of(und, v)))
        images[name] = image_entry(v.K, v.R, v.t, f"undistorted/images/{name}", depth_rel)

    candidates = candidate_pairs(views, o.min_dist, o.max_dist, o.min_covisible)
    selected = sample_pairs(candidates, o.bin_deg, o.pairs_per_bin, o.seed)
    pairs = [{"image0": c.image0, "image1": c.image1, "rotation_deg": c.rotation_deg,
              "distance_m": c.distance_m, "synthetic": False} for c in selected]
    covisible = [c.covisible for c in selected]
    synthetic_meta: dict[str, dict] = {}
    if o.synthetic_roll:
        # rolled pictures are named by source and roll only: drop them when the model changed
        stamp, digest = output / "synthetic" / "source.sha1", _model_digest(sfm_dir / "sparse" / "0")
        if not (stamp.is_file() and stamp.read_text() == digest):
            shutil.rmtree(output / "synthetic", ignore_errors=True)
            stamp.parent.mkdir(parents=True)
            stamp.write_text(digest)
        plans = plan_synthetic(candidates, selected, o.bin_deg, o.pairs_per_bin, o.seed)
        logger.info("[bev] %d synthetic-roll pairs to fill the bins", len(plans))
        for plan in plans:
            src = views[plan.source.image1]
            name = synthetic_name(src.name, plan.roll_deg)
            if name not in images:
                K2, R2, t2, size, A = roll_camera(src.K, src.R, src.t, src.width, src.height,
                                                  plan.roll_deg)
                path = output / name
                if not path.is_file():  # the name encodes source and roll: same picture
                    from ...features.images import read_image
                    img = read_image(output / images[src.name]["file"])
                    path.parent.mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(path), roll_image(img, A, size))
                depth_rel = f"depth/{name}.npz"  # full name: a.jpg and a.png never collide
                save_depth(output / depth_rel,
                           sparse_depth(K2, R2, t2, size[0], size[1], points_of(und, src)))
                images[name] = image_entry(K2, R2, t2, name, depth_rel)
                synthetic_meta[name] = {"source": src.name, "roll_deg": plan.roll_deg}
            v0 = views[plan.source.image0]
            angle = inplane_angle_deg(v0.R, np.asarray(images[name]["R"]))
            pairs.append({"image0": v0.name, "image1": name, "rotation_deg": angle,
                          "distance_m": plan.source.distance_m, "synthetic": True})
            covisible.append(plan.source.covisible)

    nb = num_bins(o.bin_deg)
    real_counts, synth_counts = [0] * nb, [0] * nb
    for p in pairs:
        (synth_counts if p["synthetic"] else real_counts)[bin_index(p["rotation_deg"], o.bin_deg)] += 1
    cand_counts = [len(b) for b in bin_candidates(candidates, o.bin_deg)]
    label = [bin_label(k, o.bin_deg) for k in range(nb)]
    meta = {
        "format_version": FORMAT_VERSION,
        "source_images": str(image_dir.resolve()),
        "sfm": str(sfm_dir.resolve()),
        "origin": geo.get("origin"),
        "crs": geo.get("crs"),
        "gps_residuals_m": geo.get("residuals"),
        "options": asdict(o),
        "num_registered_images": len(views),
        "num_candidates": len(candidates),
        "num_pairs": len(pairs),
        "num_synthetic_pairs": sum(p["synthetic"] for p in pairs),
        "counts_per_bin": {label[k]: real_counts[k] + synth_counts[k] for k in range(nb)},
        "real_counts_per_bin": dict(zip(label, real_counts)),
        "synthetic_counts_per_bin": dict(zip(label, synth_counts)),
        "candidate_counts_per_bin": dict(zip(label, cand_counts)),
        "pair_covisible_points": covisible,
        "synthetic_images": synthetic_meta,
        "conventions": {
            "pose": "R, t = cam_from_world (x_cam = R X + t), local ENU metres around origin",
            "pixels": "top-left pixel centre at (0, 0) (K's cx, cy = COLMAP's minus 0.5)",
            "camera": "PINHOLE; pictures undistorted by pycolmap.undistort_images",
            "depth": "float32 (H, W) metres, z in camera frame, 0 = unknown; npz key 'depth'; "
                     "z-buffer of the 3D points the image observes",
            "rotation_deg": "atan2(M10 - M01, M00 + M11) of M = upper-left 2x2 of R1 R0^T, in [0, 360)",
            "bins": f"bin k = [k*{o.bin_deg:g}, (k+1)*{o.bin_deg:g}) degrees, keyed by lower edge",
            "paths": "relative to the folder of bev.json",
        },
        "build_time_s": None,
    }
    data = {"images": images, "pairs": pairs, "meta": meta}
    meta["build_time_s"] = round(time.perf_counter() - t0, 1)
    write_bev(output / BEV_JSON, data)
    if plot:
        plot_histogram(real_counts, synth_counts, o.bin_deg, output / HISTOGRAM_PNG,
                       f"{len(pairs)} pairs ({meta['num_synthetic_pairs']} synthetic) from "
                       f"{len(views)} images, {o.min_dist:g}-{o.max_dist:g} m")
    logger.info("[bev] %d pairs (%d synthetic) from %d candidates -> %s", len(pairs),
                meta["num_synthetic_pairs"], len(candidates), output / BEV_JSON)
    return data

