"""Third-party extractors: a plugin package registered by entry point works like a built-in,
from Python and from the command line (extract, then a whole reconstruct of real photos)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from drkf_sfm.features import extract, extractors, h5io

from conftest import CALITERRA, CALITERRA_SUBSET, exif_segment

PLUGIN = '''
"""A plugin extractor: OpenCV SIFT with plain L2-normalised descriptors."""
import cv2
import numpy as np
from drkf_sfm.features.extractors import Extractor, finalize


class TinySIFT(Extractor):
    """SIFT from a plugin package (test)."""
    name = "tiny-sift"
    descriptor_dim = 128
    default_conf = {"max_keypoints": 1024, "contrast_threshold": 0.02}

    def _extract(self, gray):
        sift = cv2.SIFT_create(nfeatures=self.max_keypoints,
                               contrastThreshold=self.conf["contrast_threshold"])
        kps, desc = sift.detectAndCompute(gray, None)
        xy = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        sc = np.array([k.response for k in kps], np.float32)
        desc = desc if desc is not None else np.zeros((0, 128), np.float32)
        return finalize(xy, sc, desc, self.max_keypoints)
'''


@pytest.fixture
def plugin_path(tmp_path, monkeypatch) -> Path:
    """An installed-looking plugin distribution (package + dist-info with entry points)."""
    root = tmp_path / "site"
    (root / "tinyfeat").mkdir(parents=True)
    (root / "tinyfeat" / "__init__.py").write_text(PLUGIN)
    info = root / "tinyfeat-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: tinyfeat\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[drkf_sfm.extractors]\ntiny-sift = tinyfeat:TinySIFT\n")
    monkeypatch.syspath_prepend(str(root))
    extractors.registry.cache_clear()
    yield root
    extractors.registry.cache_clear()


def _images(tmp_path: Path, names, side: int = 640) -> Path:
    """Downscaled copies (EXIF kept), so the reconstruction is quick."""
    import cv2

    d = tmp_path / "images"
    d.mkdir()
    for n in names:
        img = cv2.imread(str(CALITERRA / n))
        s = side / max(img.shape[:2])
        ok, enc = cv2.imencode(".jpg", cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA))
        enc = enc.tobytes()
        (d / n).write_bytes(enc[:2] + exif_segment((CALITERRA / n).read_bytes()) + enc[2:])
    return d


needs_data = pytest.mark.skipif(not CALITERRA.is_dir(), reason="caliterra images not available")


def test_plugin_is_registered_with_its_settings(plugin_path):
    assert "tiny-sift" in extractors.registry()
    assert extractors.available_extractors()["tiny-sift"]
    ex = extractors.get_extractor({"name": "tiny-sift", "contrast_threshold": 0.01}, device="cpu")
    assert ex.max_keypoints == 1024 and ex.conf["contrast_threshold"] == 0.01
    assert extractors.fingerprint_of({"name": "tiny-sift", "contrast_threshold": 0.01}) == ex.fingerprint
    with pytest.raises(Exception, match="unknown setting"):
        extractors.get_extractor({"name": "tiny-sift", "nms": 3})


@needs_data
def test_plugin_extracts_from_python(plugin_path, tmp_path):
    images = _images(tmp_path, CALITERRA_SUBSET[:2])
    conf = {"output": "feats-tiny", "model": {"name": "tiny-sift", "max_keypoints": 300},
            "preprocessing": {"grayscale": True, "resize_max": 800}}
    path = extract.main(conf, images, tmp_path / "f.h5")
    feats = h5io.read_features(path, CALITERRA_SUBSET[0])
    assert 100 < len(feats["keypoints"]) <= 300 and feats["descriptors"].shape == (128, len(feats["keypoints"]))
    recorded = h5io.read_conf(path)
    assert recorded["output"] == "feats-tiny" and recorded["model"]["name"] == "tiny-sift"


@needs_data
@pytest.mark.slow
def test_plugin_runs_extract_and_reconstruct_from_the_command_line(plugin_path, tmp_path):
    images = _images(tmp_path, CALITERRA_SUBSET)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(plugin_path), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "drkf_sfm.cli"]
    out = subprocess.run(cmd + ["extract", "--help"], env=env, capture_output=True, text=True)
    assert "tiny-sift" in out.stdout
    subprocess.run(cmd + ["extract", str(images), "--features", "tiny-sift", "-o", str(tmp_path / "f.h5"),
                          "--device", "cpu"], env=env, check=True, capture_output=True)
    assert len(h5io.list_names(tmp_path / "f.h5")) == len(CALITERRA_SUBSET)
    # the orthophoto at 10 cm, as the shared reconstruction fixture makes it: a ninth of the time
    res = subprocess.run(cmd + ["reconstruct", str(images), "--features", "tiny-sift", "--output",
                                str(tmp_path / "out"), "--device", "cpu", "--ortho-gsd", "0.1"],
                         env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["registered"] >= 6
