"""Rolling-shutter correction of a mapped model, from the photos' capture times.

A rolling-shutter sensor exposes its rows one after the other over the readout time; a drone
moving at v during it sees row y from a centre displaced by ``v * tau(y)``, with
``tau(y) = readout * (y / height - 0.5)`` (0 at the middle row, the pose the model holds). The
mapper's global-shutter model absorbs that skew into the poses and the ground (simulated:
about 0.5 m of camera error per metre of motion during the readout, docs/results/sfm.md).

COLMAP 4 / pycolmap have no rolling-shutter camera. OpenSfM's ``rs_correct`` (which ODM runs
with ``--rolling-shutter``, its readout times from a table of cameras) estimates each shot's
velocity from its neighbours in capture time and corrects the observations from it. This does
the same on a pycolmap model: each photo's velocity from the model's camera centres and the EXIF
capture times of its neighbours in time; each observation moved to where a global-shutter
camera at the photo's pose would have seen its 3D point; then a bundle adjustment of poses and
points; twice, each time from the original observations. The camera's own rotation during the
readout is not modelled (a gimbal holds it).
"""

from __future__ import annotations

import logging
from datetime import datetime
from pathlib import Path
from typing import Mapping

import numpy as np
import pycolmap

from .exif import read_exif

logger = logging.getLogger(__name__)

ITERATIONS = 2
# neighbours in time further apart than this are not the same pass of the flight
MAX_GAP_S = 30.0
# the side of a photo whose step continues its own direction within this angle is its strip
STRAIGHT_DEG = 30.0


def capture_time(path: str | Path) -> float | None:
    """Seconds (POSIX, local time as written) of ``DateTimeOriginal`` plus
    ``SubSecTimeOriginal`` when there is one; None without a capture time."""
    tags = read_exif(path)
    stamp = tags.get("DateTimeOriginal") or tags.get("DateTime")
    if not isinstance(stamp, str):
        return None
    try:
        t = datetime.strptime(stamp.strip("\0 ")[:19], "%Y:%m:%d %H:%M:%S").timestamp()
    except ValueError:
        return None
    sub = str(tags.get("SubSecTimeOriginal") or "").strip("\0 ")
    return t + (float(f"0.{sub}") if sub.isdigit() else 0.0)


def capture_times(image_dir: str | Path, names: list[str]) -> dict[str, float]:
    """The capture time of each photo of ``names`` that has one."""
    out = {}
    for n in names:
        t = capture_time(Path(image_dir) / n)
        if t is not None:
            out[n] = t
    return out


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    return float(a @ b / (na * nb)) if na > 0 and nb > 0 else -1.0


def velocities(centres: Mapping[str, np.ndarray], times: Mapping[str, float]
               ) -> dict[str, np.ndarray]:
    """Each photo's velocity (model units a second) from the centres of its neighbours in time.

    Within a straight run, the central difference; at a turn (the steps before and after differ
    by more than STRAIGHT_DEG), the side whose step continues the step beyond it, so the
    last photo of a strip takes its strip's velocity, not the turn's. Photos without a neighbour
    within MAX_GAP_S get none."""
    order = sorted((times[n], n) for n in centres if n in times)
    t = np.array([o[0] for o in order])
    c = np.array([centres[o[1]] for o in order])
    out = {}
    for i, (_, name) in enumerate(order):
        prev = i - 1 if i > 0 and 0 < t[i] - t[i - 1] <= MAX_GAP_S else None
        nxt = i + 1 if i + 1 < len(t) and 0 < t[i + 1] - t[i] <= MAX_GAP_S else None
        if prev is None and nxt is None:
            continue
        if prev is not None and nxt is not None:
            back, ahead = c[i] - c[prev], c[nxt] - c[i]
            if _cos(back, ahead) >= np.cos(np.radians(STRAIGHT_DEG)):
                out[name] = (c[nxt] - c[prev]) / (t[nxt] - t[prev])
                continue
            # a turn: keep the side that is straight on beyond the neighbour
            back_ok = _cos(c[prev] - c[prev - 1], back) if prev > 0 else -1.0
            ahead_ok = _cos(c[nxt + 1] - c[nxt], ahead) if nxt + 1 < len(t) else -1.0
            if ahead_ok > back_ok:
                prev = None
            else:
                nxt = None
        a, b = (prev, i) if nxt is None else (i, nxt)
        out[name] = (c[b] - c[a]) / (t[b] - t[a])
    return out


def adjust(rec: pycolmap.Reconstruction) -> None:
    """The bundle adjustment after each correction: the lens too, since the skew the
    global-shutter mapping absorbed sits partly in its focal."""
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    opts.refine_extra_params = opts.refine_principal_point = False
    pycolmap.bundle_adjustment(rec, opts)


def _observations(image: pycolmap.Image) -> tuple[np.ndarray, np.ndarray]:
    """(indices, point3D ids) of the image's 2D points that have a 3D point."""
    idx = np.array([j for j, p in enumerate(image.points2D) if p.has_point3D()], dtype=np.int64)
    ids = np.array([image.points2D[j].point3D_id for j in idx], dtype=np.int64)
    return idx, ids


def correct(rec: pycolmap.Reconstruction, times: Mapping[str, float], readout_s: float,
            iterations: int = ITERATIONS) -> dict:
    """Correct ``rec`` in place for a rolling shutter of ``readout_s`` (top row first), from the
    capture ``times`` by photo name; returns what was done (for report.json)."""
    images = {im.image_id: im for im in rec.images.values() if im.has_pose}
    original = {}  # image id -> (2D point indices, their 3D point ids, observed xy)
    for image_id, im in images.items():
        idx, ids = _observations(im)
        original[image_id] = (idx, ids, np.array([im.points2D[j].xy for j in idx]).reshape(-1, 2))
    shifts: list[float] = []
    speeds: dict[str, float] = {}
    for _ in range(iterations):
        centres = {im.name: im.projection_center() for im in images.values()}
        vel = velocities(centres, times)
        shifts = []
        for image_id, im in images.items():
            idx, ids, xy = original[image_id]
            v = vel.get(im.name)
            if v is None or not len(idx):
                continue
            cam = im.camera
            xyz = np.array([rec.points3D[p].xyz for p in ids])
            pose = im.cam_from_world()
            in_cam = xyz @ pose.rotation.matrix().T + pose.translation
            tau = readout_s * (xy[:, 1] / cam.height - 0.5)
            moved = in_cam - tau[:, None] * (pose.rotation.matrix() @ v)[None, :]
            fix = cam.img_from_cam(in_cam) - cam.img_from_cam(moved)
            for k, j in enumerate(idx):
                im.points2D[int(j)].xy = xy[k] + fix[k]
            shifts.append(float(np.median(np.linalg.norm(fix, axis=1))))
            speeds[im.name] = float(np.linalg.norm(v))
        adjust(rec)
    done = {"readout_s": readout_s, "photos_corrected": len(shifts), "photos": len(images),
            "median_shift_px": round(float(np.median(shifts)), 3) if shifts else None,
            "median_speed": round(float(np.median(list(speeds.values()))), 3) if speeds else None,
            "iterations": iterations}
    logger.info("[map] rolling-shutter correction (%.0f ms readout): %d of %d photos, median "
                "shift %s px", 1000 * readout_s, done["photos_corrected"], len(images),
                done["median_shift_px"])
    return done
