"""The orthophoto and surface model against a simulated survey's truth.

A survey is rendered (``simulate-survey``: known terrain and ground texture), reconstructed
with the product's defaults, and its ``dsm.tif`` and ``orthophoto.tif`` compared with the truth:

* DSM: the height error of every cell that holds points, against the terrain at the cell's
  centre (median and 90 %, and as a share of the flying height);
* orthophoto: checkpoints on a grid; at each, the true ground texture is rendered for the same
  pixels and the shift between it and the orthophoto measured by phase correlation
  (``cv2.phaseCorrelate``); the geolocation error is the median shift, in ground pixels (GSD),
  over the checkpoints whose correlation peak is clear.

    python pipelines/bench_ortho.py --output outputs/bench_ortho [--photos 36] [--gps-noise 1 2]

The orthophoto can be no better placed than the model's geo-registration, which comes from the
photos' GPS: with consumer GPS (the simulator's default, 1 m horizontal and 2 m vertical noise)
the block's tilt is known to a few milliradians, a shift of that many decimetres on the ground
at 100 m. So the scores also give the model's own pose errors against the truth (mean camera
centre error, and the block's mean rotation error as a ground shift at the flying height), and
``--gps-noise 0.02 0.05`` (RTK-grade tags) measures the orthophoto itself. ``--gps-std`` sets the
prior's standard deviation to match. ``--from-truth OUT`` checks the orthophoto and DSM stages
alone: the model in ``OUT`` gets the true cameras and its points the true terrain heights, and
``drkf-sfm export`` rebuilds both files from it (into ``OUT-truth``) before scoring.

Prints one JSON line and writes ``bench_ortho.json`` in the scored output folder.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("TQDM_MININTERVAL", "30")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from drkf_sfm.atomic import write_json  # noqa: E402
from drkf_sfm.sfm import reconstruct  # noqa: E402
from drkf_sfm.sim import Scene, SimConf, simulate  # noqa: E402

PATCH = 96
MIN_RESPONSE = 0.15


def load_truth(survey_dir: Path) -> tuple[dict, SimConf, Scene]:
    """The simulated survey's ``truth.json``, its conf and its scene (terrain and texture)."""
    truth = json.loads((survey_dir / "truth.json").read_text())
    conf = SimConf(**{k: tuple(v) if isinstance(v, list) else v for k, v in truth["conf"].items()})
    return truth, conf, Scene(conf)


def truth_axes(frame, truth_frame) -> np.ndarray:
    """The truth's ENU axes (columns) in the model's frame: the two origins differ, and so do
    their ENU frames, by a small rotation."""
    zero = frame.lla_to_enu(truth_frame.enu_to_lla(np.zeros((3, 3))))
    return (frame.lla_to_enu(truth_frame.enu_to_lla(np.eye(3) * 100.0)) - zero).T / 100.0


def score(out: Path, survey_dir: Path) -> dict:
    """The DSM's and the orthophoto's errors of the reconstruction in ``out`` against the truth
    of the simulated survey in ``survey_dir``."""
    import rasterio
    from drkf_sfm.export.crs import Frame

    truth, conf, scene = load_truth(survey_dir)
    report = json.loads((out / "report.json").read_text())
    origin = report["georegistration"]["origin"]
    frame = Frame.for_origin((origin["lat"], origin["lon"], origin["alt"]))
    truth_frame = Frame.for_origin(tuple(conf.origin))

    def to_truth_enu(xyz_map: np.ndarray) -> np.ndarray:
        """Map coordinates -> the simulator's ENU frame (where its terrain and texture live)."""
        return truth_frame.lla_to_enu(frame.map_to_lla(xyz_map))

    with rasterio.open(out / "dsm.tif") as d:
        z = d.read(1)
        tags = d.tags()
        cells = np.argwhere(z != d.nodata)
        xs, ys = rasterio.transform.xy(d.transform, cells[:, 0], cells[:, 1])
    pts = to_truth_enu(np.c_[xs, ys, z[cells[:, 0], cells[:, 1]]])
    dz = np.abs(pts[:, 2] - scene.terrain.height(pts[:, 0], pts[:, 1]))
    with rasterio.open(out / "orthophoto.tif") as o:
        rgba = o.read()
        transform, gsd = o.transform, o.res[0]
    gray = cv2.cvtColor(np.moveaxis(rgba[:3], 0, -1), cv2.COLOR_RGB2GRAY).astype(np.float32)
    alpha = rgba[3] > 0
    h, w = gray.shape
    shifts, responses = [], []
    win = cv2.createHanningWindow((PATCH, PATCH), cv2.CV_32F)
    for r in range(PATCH, h - PATCH, PATCH * 2):
        for c in range(PATCH, w - PATCH, PATCH * 2):
            if not alpha[r:r + PATCH, c:c + PATCH].all():
                continue
            rr, cc = np.mgrid[r:r + PATCH, c:c + PATCH]
            mx, my = rasterio.transform.xy(transform, rr.ravel(), cc.ravel())
            enu = to_truth_enu(np.c_[mx, my, np.zeros(len(mx))])
            patch = scene.texture.sample(enu[:, 0], enu[:, 1]).reshape(PATCH, PATCH, 3)
            patch = cv2.cvtColor(patch.astype(np.float32), cv2.COLOR_BGR2GRAY)
            (dx, dy), resp = cv2.phaseCorrelate(patch, gray[r:r + PATCH, c:c + PATCH], win)
            responses.append(resp)
            if resp >= MIN_RESPONSE:
                shifts.append((dx, dy))
    shifts = np.array(shifts).reshape(-1, 2)
    pose = pose_errors(out, truth, frame, truth_frame)
    dist = np.hypot(shifts[:, 0], shifts[:, 1])
    export = json.loads((out / "export.json").read_text()).get("orthophoto", {})
    focal = next(iter((report.get("focal_vs_prior") or {}).values()), {})
    return {"photos": conf.photos, "registered": report["registered"],
            "verdict": report["verdict"]["verdict"], "altitude_m": conf.altitude,
            "focal_vs_truth": focal.get("ratio"),
            "dsm_cells_with_points_median_error_m": float(np.median(dz)) if len(dz) else None,
            "dsm_error_90_m": float(np.percentile(dz, 90)) if len(dz) else None,
            "dsm_median_error_share_of_altitude": float(np.median(dz) / conf.altitude) if len(dz) else None,
            "dsm_smoothing_m": float(tags.get("smoothing_m", "nan")),
            "ortho_gsd_m": gsd, "checkpoints": len(responses), "checkpoints_matched": len(dist),
            "ortho_geolocation_median_gsd": float(np.median(dist)) if len(dist) else None,
            "ortho_geolocation_90_gsd": float(np.percentile(dist, 90)) if len(dist) else None,
            "ortho_median_shift_gsd": [float(v) for v in np.median(shifts, 0)] if len(dist) else None,
            "ortho_seconds": export.get("seconds"), "map_s": report["timings_s"].get("map"), **pose}


def pose_errors(out: Path, truth: dict, frame, truth_frame) -> dict:
    """The model's cameras against the truth, in the model's frame: mean centre error (m), the
    mean rotation error of the block (mrad, about east, north, up) and the ground shift that
    rotation gives at the flying height (m, east and north), and the spread of both."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    axes = truth_axes(frame, truth_frame)
    by_name = {t["name"]: t for t in truth["images"]}
    rot, centre = [], []
    for im in rec.images.values():
        t = by_name.get(im.name)
        if t is None or not im.has_pose:
            continue
        R_true = np.array(t["R"]) @ axes.T
        err = im.cam_from_world().rotation.matrix().T @ R_true  # the world turn between them
        rot.append(cv2.Rodrigues(err)[0].ravel())
        centre.append(im.projection_center() - frame.lla_to_enu(np.array([t["centre_wgs84"]]))[0])
    if not rot:
        return {}
    rot, centre = np.array(rot), np.array(centre)
    altitude = float(truth["conf"]["altitude"])
    tilt = rot.mean(0)
    return {"camera_centre_mean_error_m": centre.mean(0).round(3).tolist(),
            "camera_centre_spread_m": centre.std(0).round(3).tolist(),
            "block_rotation_mean_error_mrad": (tilt * 1000).round(2).tolist(),
            "camera_rotation_spread_mrad": (rot.std(0) * 1000).round(2).tolist(),
            "ground_shift_from_block_tilt_m": [round(-altitude * tilt[1], 3), round(altitude * tilt[0], 3)]}


def truth_model(src: Path, survey_dir: Path) -> Path:
    """A copy of the output folder ``src`` whose model has the simulator's true cameras (in the
    model's frame) and points at the true terrain height, with ``orthophoto.tif`` and
    ``dsm.tif`` rebuilt by ``drkf-sfm export``: what the two stages make of a perfect model."""
    import shutil
    import subprocess

    import pycolmap
    from drkf_sfm.export.crs import Frame

    dst = src.with_name(src.name + "-truth")
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("orthophoto.tif", "dsm.tif"))
    truth, conf, scene = load_truth(survey_dir)
    o = json.loads((dst / "report.json").read_text())["georegistration"]["origin"]
    frame, truth_frame = Frame.for_origin((o["lat"], o["lon"], o["alt"])), Frame.for_origin(tuple(conf.origin))
    axes = truth_axes(frame, truth_frame)
    rec = pycolmap.Reconstruction(str(dst / "sparse" / "0"))
    cam = truth["camera"]
    for c in rec.cameras.values():
        fx, fy, cx, cy = cam["params"]
        c.params = {"SIMPLE_RADIAL": [fx, cx, cy, 0.0], "PINHOLE": [fx, fy, cx, cy]}.get(
            c.model.name, [fx, fy, cx, cy] + [0.0] * (len(c.params) - 4))
    by_name = {t["name"]: t for t in truth["images"]}
    for im in rec.images.values():
        t = by_name[im.name]
        R = np.array(t["R"]) @ axes.T
        c = frame.lla_to_enu(np.array([t["centre_wgs84"]]))[0]
        rec.frames[im.frame_id].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c)
    for p in rec.points3D.values():
        q = truth_frame.lla_to_enu(frame.enu_to_lla(p.xyz[None]))[0]
        q[2] = scene.terrain.height(q[:1], q[1:2])[0]
        p.xyz = frame.lla_to_enu(truth_frame.enu_to_lla(q[None]))[0]
    rec.write(str(dst / "sparse" / "0"))
    subprocess.run(["drkf-sfm", "export", str(dst)], check=True, capture_output=True)
    return dst


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--output", type=Path, default=Path("outputs/bench_ortho"))
    p.add_argument("--photos", type=int, default=36)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--gps-noise", type=float, nargs=2, default=None, metavar=("H", "V"),
                   help="EXIF GPS error std (m), horizontal and vertical (default: the simulator's)")
    p.add_argument("--gps-std", type=float, nargs=2, default=None, metavar=("H", "V"),
                   help="the GPS prior's std (m) for reconstruct (default: the product's)")
    p.add_argument("--score", type=Path, default=None, metavar="OUT",
                   help="only score this output folder of the same survey (e.g. a 'map' run)")
    p.add_argument("--from-truth", type=Path, default=None, metavar="OUT",
                   help="score the orthophoto and DSM stages alone on OUT's model with the true "
                        "cameras and terrain heights (written to OUT-truth)")
    args = p.parse_args()
    extra = {"gps_noise": tuple(args.gps_noise)} if args.gps_noise else {}
    conf = SimConf(photos=args.photos, width=640, height=480, seed=args.seed, yaw_jitter=3.0, **extra)
    survey_dir = args.output / "survey"
    simulate(conf, survey_dir, progress=False)
    out, wall = args.score, None
    if args.from_truth is not None:
        out = truth_model(args.from_truth, survey_dir)
    if out is None:
        out = args.output / "recon"
        t0 = time.perf_counter()
        reconstruct.run(survey_dir / "images", out, device="cpu",
                        **({"gps_std": tuple(args.gps_std)} if args.gps_std else {}))
        wall = round(time.perf_counter() - t0, 1)
    row = {**score(out, survey_dir), "folder": str(out), "reconstruct_wall_s": wall,
           "command": "python pipelines/bench_ortho.py " + " ".join(sys.argv[1:])}
    print(json.dumps(row))
    write_json(out / "bench_ortho.json", row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
