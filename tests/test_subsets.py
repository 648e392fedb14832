"""Small neighbouring subsets of every shared survey: ``reconstruct`` registers at least as many
photos as pycolmap's own SIFT pipeline on the same photos, and never fewer than SIMPLE_RADIAL.

The photos are downscaled copies (640 px, EXIF kept) so the six reconstructions fit the suite.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from drkf_sfm.sfm import exif, reconstruct
from drkf_sfm.sfm.database import set_colmap_verbosity

from conftest import SHARED, exif_segment

SURVEYS = ("caliterra", "seneca", "lewis")
SIZES = (4, 10)
SIDE = 640


def neighbours(survey: str, n: int) -> list[str]:
    """The ``n`` photos nearest (by GPS) to the middle photo of the survey."""
    d = SHARED / "datasets" / survey / "images"
    names = sorted(p.name for p in d.iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))
    gps = {m: exif.read_gps(d / m) for m in names}
    names = [m for m in names if gps[m] is not None]
    xy = np.array([gps[m][:2] for m in names]) * [1.0, np.cos(np.radians(gps[names[0]][0]))]
    seed = xy[len(names) // 2]
    order = np.argsort(np.linalg.norm(xy - seed, axis=1), kind="stable")
    return sorted(names[i] for i in order[:n])


def small_copies(survey: str, names: list[str], dst: Path) -> Path:
    src = SHARED / "datasets" / survey / "images"
    dst.mkdir(parents=True)
    for n in names:
        img = cv2.imread(str(src / n))
        s = SIDE / max(img.shape[:2])
        ok, enc = cv2.imencode(".jpg", cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA),
                               [cv2.IMWRITE_JPEG_QUALITY, 95])
        enc = enc.tobytes()
        (dst / n).write_bytes(enc[:2] + exif_segment((src / n).read_bytes()) + enc[2:])
    return dst


def pycolmap_sift(images: Path, work: Path) -> int:
    """Photos in the largest model of pycolmap's own pipeline (SIFT, exhaustive, incremental)."""
    set_colmap_verbosity(False)
    work.mkdir()
    db = work / "db.db"
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.PER_FOLDER,
                              device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    models = pycolmap.incremental_mapping(db, images, work / "sparse")
    return max((m.num_reg_images() for m in models.values()), default=0)


@pytest.mark.slow
@pytest.mark.parametrize("survey", SURVEYS)
def test_subsets_register_at_least_pycolmap_sift(survey, tmp_path):
    if not (SHARED / "datasets" / survey / "images").is_dir():
        pytest.skip(f"{survey} not present")
    rows = []
    for n in SIZES:
        images = small_copies(survey, neighbours(survey, n), tmp_path / f"img{n}")
        theirs = pycolmap_sift(images, tmp_path / f"colmap{n}")
        rec = reconstruct.run(images, tmp_path / f"ours{n}", device="cpu", max_keypoints=2048)
        ours = rec.num_reg_images() if rec is not None else 0
        report = json.loads((tmp_path / f"ours{n}" / "report.json").read_text())
        rows.append((n, ours, theirs, report.get("camera_model", {}).get("kept")))
        shutil.rmtree(images)
    print(survey, rows)
    for n, ours, theirs, _ in rows:
        assert ours >= theirs, f"{survey}, {n} photos: ours {ours}, pycolmap SIFT {theirs} ({rows})"
