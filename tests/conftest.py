"""Shared test paths (the read-only ../shared folder beside the repository) and helpers."""

import importlib.util
import shutil
import time
from pathlib import Path

import pytest

import drkf_sfm  # noqa: F401  (before any test imports pycolmap: drkf_sfm/_zlib.py)
from drkf_sfm.features import confs as feature_confs
from drkf_sfm.sfm import exif

_REPO = Path(__file__).resolve().parents[1]
SHARED = next((p / "shared" for p in _REPO.parents if (p / "shared" / "datasets").is_dir()),
              _REPO.parent / "shared")
CALITERRA = SHARED / "datasets" / "caliterra" / "images"

# The small real reconstruction that test_reconstruct and test_export share (built once per
# session): the product's default features and matcher (drkf-v3-wide, matched steered) on two neighbouring
# strips flown in opposite directions (images rotated ~180 deg between them), 4 images each:
# GPS spread 44 x 30 m, far from a straight line.
RECON_FEATURES = feature_confs.DEFAULT
RECON_MAX_KEYPOINTS = 2048
ORTHO_GSD = 0.1
CALITERRA_SUBSET = ["IMG_9388.jpg", "IMG_9389.jpg", "IMG_9390.jpg", "IMG_9391.jpg",
                    "IMG_9396.jpg", "IMG_9397.jpg", "IMG_9398.jpg", "IMG_9399.jpg"]


@pytest.fixture(scope="session")
def caliterra_recon(tmp_path_factory):
    """One full ``reconstruct`` of CALITERRA_SUBSET: {images, out, rec, seconds}."""
    from drkf_sfm.sfm import reconstruct

    if not CALITERRA.is_dir():
        pytest.skip("caliterra dataset not present")
    root = tmp_path_factory.mktemp("recon")
    images = root / "images"
    images.mkdir()
    for n in CALITERRA_SUBSET:
        shutil.copy(CALITERRA / n, images / n)
    out = root / "out"
    t0 = time.perf_counter()
    # the orthophoto at 10 cm (the photos' own pixel is 3.4 cm): the same code, a ninth of the time
    rec = reconstruct.run(images, out, features=RECON_FEATURES, pairs="gps", num_neighbors=7,
                           max_keypoints=RECON_MAX_KEYPOINTS, device="cpu", ortho_gsd=ORTHO_GSD)
    return {"images": images, "out": out, "rec": rec, "seconds": time.perf_counter() - t0}


def copy_outputs(out: Path, dst: Path) -> Path:
    """What the exports read of an output folder (not matches.h5), into a folder a test may
    change."""
    dst.mkdir(parents=True)
    shutil.copytree(out / "sparse", dst / "sparse")
    for f in ("report.json", "database.db", "features.h5", "export.json"):
        shutil.copy(out / f, dst / f)
    return dst


def load_pipeline(name: str):
    """Import ``pipelines/NAME.py`` (a script folder, not a package) as a module."""
    spec = importlib.util.spec_from_file_location(name, _REPO / "pipelines" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def exif_segment(jpeg: bytes) -> bytes:
    """The APP1 Exif segment (marker included) of a JPEG."""
    segment = exif.app1_segment(jpeg)
    assert segment, "no Exif segment"
    return segment


def add_tracks(rec, X, observations: dict) -> None:
    """Add to ``rec`` each point ``X[p]`` seen at least twice, ``observations[p]`` being its
    (image id, point2D index) pairs, and link those 2D points to it (synthetic models)."""
    import pycolmap

    for p, els in observations.items():
        if len(els) >= 2:
            track = pycolmap.Track()
            for i, j in els:
                track.add_element(i, j)
            pid = rec.add_point3D(X[p], track)
            for i, j in els:
                rec.image(i).set_point3D_for_point2D(j, pid)
