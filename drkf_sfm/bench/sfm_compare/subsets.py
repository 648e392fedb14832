"""Small neighbouring subsets of a survey: ours against pycolmap's own SIFT pipeline.

A pilot's smallest jobs (a few photos of one spot) are where a camera model or a focal prior
goes wrong first. For each survey and size ``n``, the ``n`` photos nearest (by GPS) to the
survey's middle photo are reconstructed by ``reconstruct`` (defaults) and by pycolmap's SIFT
pipeline (exhaustive matching, incremental mapping, its defaults); the table compares photos
registered (in the model kept: ours after its second pass, SIFT's largest), the models the
mapper made, points and reprojection error, and for a simulated survey (``truth.json`` beside
its image folder) the pose errors against the truth (``pipelines/bench_subsets.py``; the CI test
``tests/test_subsets.py`` runs sizes 4 and 8 on 640 px copies).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import pycolmap

from ...features.images import list_images
from ...sfm import exif, reconstruct
from ...sfm.database import set_colmap_verbosity
from ...sim.truth import TRUTH_FILE, Truth, pose_errors


def neighbours(image_dir: Path, n: int) -> list[str]:
    """The ``n`` photos nearest (by EXIF GPS) to the middle photo of the survey, sorted."""
    names = list_images(image_dir)
    gps = {m: exif.read_gps(image_dir / m) for m in names}
    names = [m for m in names if gps[m] is not None]
    if not names:
        return []
    xy = np.array([gps[m][:2] for m in names]) * [1.0, np.cos(np.radians(gps[names[0]][0]))]
    seed = xy[len(names) // 2]
    order = np.argsort(np.linalg.norm(xy - seed, axis=1), kind="stable")
    return sorted(names[i] for i in order[:n])


def copy_photos(src: Path, names: Sequence[str], dst: Path, side: int | None = None) -> Path:
    """``names`` of ``src`` into ``dst``: linked as they are, or re-encoded with the long side
    ``side`` px and their EXIF kept (the focal prior is rescaled from EXIF's pixel size)."""
    dst.mkdir(parents=True, exist_ok=True)
    for n in names:
        out = dst / n
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.exists():
            continue
        if side is None:
            out.symlink_to((src / n).resolve())
            continue
        img = cv2.imread(str(src / n))
        s = side / max(img.shape[:2])
        ok, enc = cv2.imencode(".jpg", cv2.resize(img, None, fx=s, fy=s,
                                                  interpolation=cv2.INTER_AREA),
                               [cv2.IMWRITE_JPEG_QUALITY, 95])
        enc = enc.tobytes()
        out.write_bytes(enc[:2] + exif.app1_segment((src / n).read_bytes()) + enc[2:])
    return dst


def _model_row(models: Sequence[pycolmap.Reconstruction], truth: Truth | None = None
               ) -> dict[str, Any]:
    recs = sorted(models, key=lambda m: m.num_reg_images(), reverse=True)
    best = recs[0] if recs else None
    row = {"registered": best.num_reg_images() if best else 0,
           "models": len(recs),
           "points": best.num_points3D() if best else 0,
           "error_px": round(best.compute_mean_reprojection_error(), 3) if best else None}
    if truth is not None and best is not None:
        e = pose_errors(best, truth)
        if "position_m" in e:
            row["position_median_m"] = round(e["position_m"]["median"], 3)
            row["rotation_median_deg"] = round(e["rotation_deg"]["median"], 3)
    return row


def pycolmap_sift(images: Path, work: Path, truth: Truth | None = None) -> dict[str, Any]:
    """pycolmap's own pipeline (SIFT on CPU, exhaustive, incremental mapping): its largest
    model's photos, points and error, and how many models it made."""
    set_colmap_verbosity(False)
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    db.unlink(missing_ok=True)
    t = time.time()
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.PER_FOLDER,
                              device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    models = list(pycolmap.incremental_mapping(db, images, work / "sparse").values())
    return {**_model_row(models, truth), "wall_s": round(time.time() - t, 1)}


def ours(images: Path, output: Path, truth: Truth | None = None, **settings: Any
         ) -> dict[str, Any]:
    """``reconstruct`` with ``settings``: its model's photos, points and error, the models
    mapping made (``sparse/models``) and the camera model it kept."""
    rec = reconstruct.run(images, output, **settings)
    report = json.loads((output / "report.json").read_text())
    models = output / "sparse" / "models"
    row = _model_row([rec] if rec is not None else [], truth)
    if models.is_dir():
        row["models"] = sum(1 for d in models.iterdir() if d.is_dir())
    row["camera_model"] = report.get("camera_model", {}).get("kept")
    verdict = report.get("verdict") or {}
    row["verdict"] = verdict.get("verdict")
    row["first_reason"] = (verdict.get("reasons") or [""])[0]
    gps = ((report.get("gps_residuals") or {}).get("horizontal_m") or {}).get("median")
    row["gps_h_median_m"] = round(gps, 2) if gps is not None else None
    # the map stage (every pass and rung) and the lens refinement, timed apart in the report
    timings = report.get("timings_s") or {}
    row["map_s"] = round(sum(timings.get(k) or 0.0 for k in ("map", "camera_model")), 1)
    return row


def run_subset(image_dir: Path, n: int, work: Path, side: int | None = None,
               **settings: Any) -> dict[str, Any]:
    """One survey and size: ours and pycolmap SIFT on the same ``n`` neighbouring photos."""
    names = neighbours(image_dir, n)
    images = copy_photos(image_dir, names, work / "images", side)
    truth_file = Path(image_dir).parent / TRUTH_FILE
    truth = Truth.load(truth_file) if truth_file.is_file() else None
    return {"n": len(names), "photos": names,
            "ours": ours(images, work / "ours", truth, **settings),
            "sift": pycolmap_sift(images, work / "colmap", truth)}


def _metres(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f} m"


def markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The side-by-side table of ``run_subset`` rows (each with a ``survey`` key)."""
    lines = ["| survey | photos | ours: registered / models mapped | pycolmap SIFT: registered / "
             "models mapped | ours: points, error (px) | SIFT: points, error (px) | "
             "camera model kept |",
             "|---|---|---|---|---|---|---|"]
    truth = any("position_median_m" in r[k] for r in rows for k in ("ours", "sift"))
    if truth:
        lines[0] += " pose error vs truth, median m / deg: ours; SIFT |"
        lines[1] += "---|"
    timed = any("map_s" in r["ours"] and "wall_s" in r["sift"] for r in rows)
    if timed:
        lines[0] += " verdict (GPS h median) | map s (lens included) / pycolmap SIFT s |"
        lines[1] += "---|---|"
    pose = lambda d: (f"{d['position_median_m']:.3f} / {d['rotation_median_deg']:.3f}"  # noqa: E731
                      if "position_median_m" in d else "-")
    for r in rows:
        o, s = r["ours"], r["sift"]
        err = lambda d: f"{d['error_px']:.3f}" if d["error_px"] is not None else "-"  # noqa: E731
        lines.append(f"| {r['survey']} | {r['n']} | {o['registered']} / {o['models']} | "
                     f"{s['registered']} / {s['models']} | {o['points']:,}, {err(o)} | "
                     f"{s['points']:,}, {err(s)} | {o.get('camera_model') or '-'} |"
                     + (f" {pose(o)}; {pose(s)} |" if truth else "")
                     + (f" {o.get('verdict') or '-'} ({_metres(o.get('gps_h_median_m'))}) | {o['map_s']:.0f} / {s['wall_s']:.0f} = "
                        f"{o['map_s'] / max(s['wall_s'], 1e-9):.2f}x |" if timed and "map_s" in o else
                        " - | - |" if timed else ""))
    return "\n".join(lines)
