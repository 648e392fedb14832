"""Image reading, extractors, the extraction stage (resize, resume, skips) and its CLI."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

from drkf_sfm import cli
from drkf_sfm.errors import UserError
from drkf_sfm.features import extract, extractors, h5io
from drkf_sfm.features.images import ImageReadError, list_images, read_image

torch.set_num_threads(1)
from conftest import CALITERRA  # noqa: E402  (../shared beside the repository)
needs_data = pytest.mark.skipif(not CALITERRA.is_dir(), reason="caliterra images not available")


def _small(name: str = "IMG_9354.jpg", size=(320, 240)) -> np.ndarray:
    return cv2.resize(read_image(CALITERRA / name), size, interpolation=cv2.INTER_AREA)


@pytest.fixture
def image_dir(tmp_path) -> Path:
    """Three small real images (PNG, so no JPEG re-encoding noise)."""
    d = tmp_path / "images"
    d.mkdir()
    for name in ("IMG_9354.jpg", "IMG_9355.jpg", "IMG_9356.jpg"):
        cv2.imwrite(str(d / name.replace(".jpg", ".png")), _small(name))
    return d


# ---------------------------------------------------------------- images

def test_list_images_recursive_sorted_any_case(tmp_path):
    for rel in ("b.JPG", "a.png", "sub/c.TIFF", "sub/deep/d.jpeg", "e.Tif", "notes.txt",
                ".hidden/x.jpg", "f.gif"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"x")
    assert list_images(tmp_path) == ["a.png", "b.JPG", "e.Tif", "sub/c.TIFF", "sub/deep/d.jpeg"]
    with pytest.raises(UserError, match="does not exist"):
        list_images(tmp_path / "missing")


@needs_data
def test_read_image_depths_and_channels(tmp_path):
    gray = read_image(CALITERRA / "IMG_9354.jpg")
    assert gray.dtype == np.uint8 and gray.shape == (1200, 1600)
    small = _small()
    cv2.imwrite(str(tmp_path / "g16.tif"), small.astype(np.uint16) * 16)  # 12-bit data in 16 bits
    img16 = read_image(tmp_path / "g16.tif")
    assert img16.dtype == np.uint8 and img16.max() == 255
    assert np.corrcoef(img16.ravel(), small.ravel())[0, 1] > 0.999
    rgba = np.dstack([small, small, small, np.full_like(small, 7)])
    cv2.imwrite(str(tmp_path / "rgba.png"), rgba)
    np.testing.assert_allclose(read_image(tmp_path / "rgba.png").astype(int), small, atol=1)
    rgb16 = (np.dstack([small] * 3).astype(np.uint16) * 257)
    cv2.imwrite(str(tmp_path / "rgb16.tiff"), rgb16)
    img = read_image(tmp_path / "rgb16.tiff")  # stretched to 0..max like the gray one
    assert img.dtype == np.uint8 and img.shape == small.shape and img.max() == 255
    assert np.corrcoef(img.ravel(), small.ravel())[0, 1] > 0.999


@pytest.mark.parametrize("content, reason", [(b"", "empty file"), (b"\xff\xd8\xff garbage" * 10, "not a decodable"),
                                             (b"hello, I am text\n", "not a decodable")])
def test_read_image_errors_are_one_line(tmp_path, content, reason):
    path = tmp_path / "bad.jpg"
    path.write_bytes(content)
    with pytest.raises(ImageReadError, match=reason) as e:
        read_image(path)
    assert "\n" not in str(e.value) and "bad.jpg" in str(e.value)
    assert isinstance(e.value, UserError)
    with pytest.raises(ImageReadError):
        read_image(tmp_path / "missing.png")


# ---------------------------------------------------------------- extractors

@needs_data
@pytest.mark.parametrize("name", ["sift", "orb", "colmap-sift"])
def test_extractor_output_contract(name):
    ex = extractors.get_extractor(name, max_keypoints=150)
    out = ex(_small())
    n = len(out["keypoints"])
    assert 20 < n <= 150
    assert out["keypoints"].dtype == np.float32 and out["keypoints"].shape == (n, 2)
    assert out["scores"].dtype == np.float32 and out["scores"].shape == (n,)
    assert out["descriptors"].dtype == np.float32 and out["descriptors"].shape == (n, ex.descriptor_dim)
    np.testing.assert_allclose(np.linalg.norm(out["descriptors"], axis=1), 1, atol=1e-5)
    assert (out["keypoints"] >= -0.5).all() and (out["keypoints"][:, 0] < 320).all()
    assert np.all(np.diff(out["scores"]) <= 0)
    again = ex(_small())
    for k in out:  # deterministic
        np.testing.assert_array_equal(out[k], again[k])


@needs_data
@pytest.mark.parametrize("name", ["xfeat", "aliked-n16rot", "disk"])
def test_optional_peer_output_contract(name):
    if not extractors.available_extractors()[name]:
        pytest.skip(f"{name}: optional package not installed")
    ex = extractors.get_extractor(name, max_keypoints=100, device="cpu")
    out = ex(_small(size=(160, 128)))
    n = len(out["keypoints"])
    assert 0 < n <= 100 and out["descriptors"].shape == (n, ex.descriptor_dim)
    assert out["keypoints"].dtype == np.float32 and out["scores"].shape == (n,)
    np.testing.assert_allclose(np.linalg.norm(out["descriptors"], axis=1), 1, atol=1e-5)
    if name in ("xfeat", "disk"):  # they describe given points (the steerer fit's path) as their own
        again = ex.describe(_small(size=(160, 128)), out["keypoints"])
        np.testing.assert_allclose(again, out["descriptors"], atol=1e-5)


@needs_data
def test_orb_l2_is_hamming():
    ex = extractors.get_extractor("orb", max_keypoints=50)
    img = _small()
    kps, raw = cv2.ORB_create(nfeatures=50).detectAndCompute(img, None)
    out = ex(img)
    d = out["descriptors"]
    bits = (d > 0).astype(np.uint8)
    ham = (bits[:, None, :] != bits[None, :, :]).sum(-1)
    l2sq = ((d[:, None] - d[None]) ** 2).sum(-1)
    np.testing.assert_allclose(l2sq, 4 * ham / d.shape[1], atol=1e-5)
    assert set(map(bytes, np.packbits(bits, axis=1))) == set(map(bytes, raw))


@needs_data
def test_colmap_sift_uses_opencv_pixel_convention():
    """COLMAP's (0.5, 0.5) centre is shifted: the same corner lands at the same place as OpenCV's."""
    img = np.zeros((120, 160), np.uint8)
    img[40:80, 60:100] = 255  # one bright square: blob centre at (79.5, 59.5) in (0, 0) convention
    img = cv2.GaussianBlur(img, (0, 0), 3)
    ex = extractors.get_extractor("colmap-sift", 50)
    kp = ex(img)["keypoints"]
    d = np.linalg.norm(kp - [79.5, 59.5], axis=1)
    assert d.min() < 0.2


def test_missing_weights_and_packages_are_user_errors(monkeypatch, tmp_path):
    avail = extractors.available_extractors()
    assert avail["sift"] and avail["orb"] and avail["colmap-sift"]
    assert set(avail) >= {"drkf", "drkf-mofa", "base", "rkf", "mofa", "aliked-n16", "aliked-n16rot",
                          "disk", "xfeat", "akaze"}
    for name, ok in avail.items():
        if not ok:
            with pytest.raises(extractors.ExtractorUnavailable) as e:
                extractors.get_extractor(name)
            assert "\n" not in str(e.value)
    with pytest.raises(UserError, match="unknown features"):
        extractors.get_extractor("superpoint")
    with pytest.raises(UserError, match="does not exist"):
        extractors.get_extractor(str(tmp_path / "nope.pt"))


def test_model_extractor_plumbing(monkeypatch):
    """With random weights (weights not shipped yet): the tensor path and the output contract."""
    from drkf_sfm import models

    torch.manual_seed(0)
    monkeypatch.setattr(models, "load_model", lambda name, device="cpu": models.build_model("base"))
    for name in ("drkf", "drkf-mofa"):
        ex = extractors.get_extractor(name, max_keypoints=40, device="cpu")
        assert ex.name == name and ex.descriptor_dim == 128
        img = (np.arange(64 * 48) % 251).astype(np.uint8).reshape(48, 64)
        out = ex(img)
        n = len(out["keypoints"])
        assert 0 < n <= 40 and out["descriptors"].shape == (n, 128)
        assert out["keypoints"].dtype == np.float32


class _ArgmaxModel(torch.nn.Module):
    """Stand-in network: one keypoint at the brightest pixel (ties: the mean of them)."""

    def extract(self, image, max_keypoints=4096):
        img = image[0, 0]
        ys, xs = torch.nonzero(img == img.max(), as_tuple=True)
        kp = torch.stack([xs.float().mean(), ys.float().mean()])[None]
        return {"keypoints": kp, "scores": torch.ones(1), "descriptors": torch.ones(1, 4)}


@pytest.mark.parametrize("upsample", [1.0, 1.5, 2.0])
def test_upsampled_network_keypoints_map_back(upsample):
    img = np.zeros((48, 64), np.uint8)
    img[20, 10] = 255
    ex = extractors.ModelExtractor(_ArgmaxModel(), "argmax", device="cpu", upsample=upsample)
    np.testing.assert_allclose(ex(img)["keypoints"][0], [10, 20], atol=0.3)
    # the cap on the enlarged size: a frame already at the cap is not enlarged
    big = np.zeros((10, extractors.MAX_NETWORK_SIDE), np.uint8)
    big[5, 1234] = 255
    np.testing.assert_allclose(ex(big)["keypoints"][0], [1234, 5], atol=1e-6)


def test_model_fingerprint_follows_the_weights(tmp_path):
    """On-disk benchmark caches are keyed by it: retrained weights must not reuse old features."""
    from drkf_sfm import models

    torch.manual_seed(0)
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    models.save_model(models.build_model("base"), a)
    models.save_model(models.build_model("base"), b)
    fa = extractors.get_extractor(str(a), max_keypoints=100, device="cpu").fingerprint
    assert fa == extractors.get_extractor(str(a), max_keypoints=100, device="cpu").fingerprint
    assert fa != extractors.get_extractor(str(b), max_keypoints=100, device="cpu").fingerprint
    assert fa != extractors.get_extractor(str(a), max_keypoints=50, device="cpu").fingerprint
    import cv2
    assert extractors.get_extractor("sift", max_keypoints=100).fingerprint == \
        f"sift-n100-cv{cv2.__version__}"
    # the conf of a features file records the same: weights digest or library version
    assert extractors.conf_version(str(a)) == fa.rsplit("-", 1)[1]
    assert extractors.conf_version("sift") == f"cv{cv2.__version__}"
    # and resumable stages read it without building the extractor
    for name, k in ((str(a), 100), ("drkf", 64), ("sift", 100), ("colmap-sift", 50)):
        assert extractors.fingerprint_of(name, k) == \
            extractors.get_extractor(name, max_keypoints=k, device="cpu").fingerprint


# ---------------------------------------------------------------- resizing

def test_resize_and_rescale_mapping():
    img = np.zeros((900, 1200), np.uint8)
    assert extract.resize_image(img, 400).shape == (300, 400)
    assert extract.resize_image(img, 2000) is img and extract.resize_image(img, None) is img
    # Pixel edges (-0.5 and W-0.5) map to edges, centres to centres.
    kp = np.array([[-0.5, -0.5], [399.5, 299.5], [0, 0], [199.5, 149.5]], np.float32)
    out = extract.rescale_keypoints(kp, (1200, 900), (400, 300))
    np.testing.assert_allclose(out, [[-0.5, -0.5], [1199.5, 899.5], [1, 1], [599.5, 449.5]], atol=1e-4)
    out = extract.rescale_keypoints(np.array([[0.0, 0.0]]), (1001, 500), (500, 250))  # per axis
    np.testing.assert_allclose(out, [[1001 / 500 * 0.5 - 0.5, 0.5]], atol=1e-5)


@needs_data
def test_keypoints_of_upscaled_copy_map_back(tmp_path):
    """SIFT on an image and on its 2x upscaled copy shrunk back by resize_max: the keypoints,
    mapped to original pixels, agree to a fraction of a pixel (without the +-0.5 shift of the
    mapping they would be off by ~0.35 px)."""
    d = tmp_path / "imgs"
    d.mkdir()
    a = _small(size=(480, 360))
    cv2.imwrite(str(d / "a.png"), a)
    cv2.imwrite(str(d / "b.png"), cv2.resize(a, (960, 720), interpolation=cv2.INTER_CUBIC))
    path = extract.main("sift", d, tmp_path / "f.h5", resize_max=480, max_keypoints=1000)
    fa, fb = h5io.read_features(path, "a.png"), h5io.read_features(path, "b.png")
    assert list(fb["image_size"]) == [960, 720]
    assert fb["keypoints"][:, 0].max() > 600  # in original pixels of b
    kb_in_a = (fb["keypoints"] + 0.5) / 2 - 0.5
    dist = np.linalg.norm(fa["keypoints"][:, None] - kb_in_a[None], axis=-1)
    nearest = dist.min(1)
    close = nearest < 1.0
    assert close.mean() > 0.7
    assert np.median(nearest) < 0.15
    offset = (kb_in_a[dist.argmin(1)] - fa["keypoints"])[close].mean(0)
    assert np.abs(offset).max() < 0.1


# ---------------------------------------------------------------- the stage

class _Counting:
    def __init__(self, inner):
        self.inner, self.calls = inner, 0
        self.name, self.descriptor_dim = inner.name, inner.descriptor_dim

    def __call__(self, gray):
        self.calls += 1
        return self.inner(gray)


@needs_data
def test_extract_resumes_and_skips_bad_images(image_dir, tmp_path, monkeypatch, caplog):
    made = []
    real = extractors.get_extractor

    def counting(name, max_keypoints=4096, device="auto"):
        made.append(_Counting(real(name, max_keypoints, device)))
        return made[-1]

    monkeypatch.setattr(extract, "get_extractor", counting)
    (image_dir / "broken.jpg").write_bytes(b"\xff\xd8 not really")
    (image_dir / "zero.png").write_bytes(b"")
    cv2.imwrite(str(image_dir / "tiny.png"), np.zeros((4, 30), np.uint8))
    out = tmp_path / "f.h5"
    with caplog.at_level(logging.WARNING):
        extract.main("sift", image_dir, out, resize_max=160, max_keypoints=100)
    assert made[-1].calls == 3
    assert h5io.list_names(out) == ["IMG_9354.png", "IMG_9355.png", "IMG_9356.png"]
    for bad in ("broken.jpg", "zero.png", "tiny.png"):
        assert any(bad in r.getMessage() and "\n" not in r.getMessage() for r in caplog.records)
    with h5py.File(out) as f:
        assert list(f["IMG_9354.png/image_size"][()]) == [320, 240]  # original size, not 160x120
        assert f["IMG_9354.png/keypoints"].attrs["uncertainty"] == pytest.approx(2.0)

    # Resume: only the unreadable images are left, so the extractor is not even built.
    made.clear()
    extract.main("sift", image_dir, out, resize_max=160, max_keypoints=100)
    assert made == []
    # Resume after losing one image: only that one is extracted again.
    with h5py.File(out, "a") as f:
        del f["IMG_9355.png"]
    extract.main("sift", image_dir, out, resize_max=160, max_keypoints=100)
    assert made[-1].calls == 1
    # Overwrite redoes all three.
    extract.main("sift", image_dir, out, resize_max=160, max_keypoints=100, overwrite=True)
    assert made[-1].calls == 3
    # Another conf (here: more keypoints) refuses to extend the file.
    with pytest.raises(UserError, match="feats-sift-n100-r160"):
        extract.main("sift", image_dir, out, resize_max=160, max_keypoints=200)


@needs_data
def test_extract_is_deterministic(image_dir, tmp_path):
    a = extract.main("sift", image_dir, tmp_path / "a.h5", resize_max=200, max_keypoints=200)
    b = extract.main("sift", image_dir, tmp_path / "b.h5", resize_max=200, max_keypoints=200)
    names = h5io.list_names(a)
    assert names == h5io.list_names(b) and len(names) == 3
    for name in names:
        fa, fb = h5io.read_features(a, name), h5io.read_features(b, name)
        for key in ("keypoints", "scores", "descriptors", "image_size"):
            np.testing.assert_array_equal(fa[key], fb[key])


@needs_data
def test_extract_with_a_network(image_dir, tmp_path, monkeypatch):
    """The model path end to end (random weights: plumbing only) with an image_list subset."""
    from drkf_sfm import models

    torch.manual_seed(0)
    monkeypatch.setattr(models, "load_model", lambda name, device="cpu": models.build_model("base"))
    out = extract.main("drkf", image_dir, tmp_path / "f.h5", image_list=["IMG_9354.png"],
                       resize_max=96, max_keypoints=64, device="cpu")
    r = h5io.read_features(out, "IMG_9354.png")
    assert r["descriptors"].shape == (128, 64) and list(r["image_size"]) == [320, 240]
    assert r["keypoints"][:, 0].max() > 96  # mapped back to 320 px wide
    assert h5io.read_conf(out)["model"]["name"] == "drkf"


@needs_data
def test_network_extraction_in_parallel_is_the_same_bytes_as_one_image_at_a_time(
        image_dir, tmp_path, monkeypatch):
    """The shipped network, one image per worker thread on one PyTorch thread each: the same
    file for 1 and 3 workers; SIFT (an OpenCV object, not promised thread-safe) stays on the
    calling thread."""
    kw = dict(resize_max=240, max_keypoints=256, device="cpu")
    one = extract.main("drkf", image_dir, tmp_path / "one.h5", workers=1, **kw)
    threads = []
    real = extract.compute_one
    monkeypatch.setattr(extract, "compute_one", lambda *a: threads.append(
        (threading.current_thread().name, torch.get_num_threads())) or real(*a))
    three = extract.main("drkf", image_dir, tmp_path / "three.h5", workers=3, **kw)
    assert len(threads) == 3
    assert all(name.startswith("drkf-worker") and n == 1 for name, n in threads)
    with h5py.File(one) as a, h5py.File(three) as b:
        for name in h5io.list_names(a):
            for key in ("keypoints", "scores", "descriptors"):
                assert a[name][key][()].tobytes() == b[name][key][()].tobytes(), (name, key)
    threads.clear()
    extract.main("sift", image_dir, tmp_path / "sift.h5", workers=3, **kw)
    assert [name for name, _ in threads] == ["MainThread"] * 3


# ---------------------------------------------------------------- CLI

def _cli_error(capsys, argv) -> str:
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"drkf-sfm {argv[0]}: error: ")
    return lines[0]


def test_cli_extract_errors(tmp_path, capsys):
    line = _cli_error(capsys, ["extract", str(tmp_path / "nope"), "-o", str(tmp_path / "f.h5"),
                               "--features", "sift"])
    assert "does not exist" in line
    (tmp_path / "empty").mkdir()
    line = _cli_error(capsys, ["extract", str(tmp_path / "empty"), "-o", str(tmp_path / "f.h5"),
                               "--features", "sift"])
    assert "no images" in line
    (tmp_path / "empty" / "a.png").write_bytes(b"x")
    (tmp_path / "afile").write_text("x")
    line = _cli_error(capsys, ["extract", str(tmp_path / "empty"), "-o",
                               str(tmp_path / "afile" / "f.h5"), "--features", "sift"])
    assert "output" in line and "f.h5" in line
    line = _cli_error(capsys, ["extract", str(tmp_path / "empty"), "-o", str(tmp_path),
                               "--features", "sift"])
    assert "is a folder" in line
    line = _cli_error(capsys, ["extract", str(tmp_path / "empty"), "-o", str(tmp_path / "g.h5"),
                               "--features", "superpoint"])
    assert "unknown features" in line


@needs_data
def test_cli_extract_runs(image_dir, tmp_path):
    out = tmp_path / "f.h5"
    assert cli.main(["extract", str(image_dir), "--output", str(out), "--features", "orb",
                     "--resize-max", "160", "--max-keypoints", "50"]) == 0
    assert len(h5io.list_names(out)) == 3
    assert h5io.read_conf(out)["output"] == "feats-orb-n50-r160"
