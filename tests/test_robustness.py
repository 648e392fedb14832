"""Fault injection (issue 7): bad input files, interrupted runs, concurrent runs, determinism.

Every input is built in tmp_path from small copies of caliterra photos; commands run through
``drkf_sfm.cli.main`` or as ``python -m drkf_sfm.cli`` subprocesses (for SIGKILL / SIGINT).
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap
import pytest

from drkf_sfm import cli
from drkf_sfm.features import h5io
from drkf_sfm.matching import pairs as pairs_mod
from drkf_sfm.sfm import database, exif, mapping

from conftest import CALITERRA, exif_segment as _exif_segment  # noqa: E402  (../shared beside the repository)
pytestmark = pytest.mark.skipif(not CALITERRA.is_dir(), reason="caliterra images not available")

# A short strip of consecutive overlapping frames (GPS, EXIF focal).
STRIP = [f"IMG_{i}.jpg" for i in range(9388, 9400)]
SIFT = ["--features", "sift", "--resize-max", "200", "--max-keypoints", "96"]


# ---------------------------------------------------------------- helpers



def _ifd(entries: list[tuple[int, int, int, bytes]], start: int) -> bytes:
    """A little-endian TIFF IFD at file offset ``start``, long values stored after it."""
    head, data = struct.pack("<H", len(entries)), b""
    data_off = start + 2 + 12 * len(entries) + 4
    for tag, typ, count, payload in entries:
        if len(payload) <= 4:
            head += struct.pack("<HHI", tag, typ, count) + payload.ljust(4, b"\0")
        else:
            head += struct.pack("<HHII", tag, typ, count, data_off + len(data))
            data += payload
    return head + struct.pack("<I", 0) + data


def _app1(orientation: int | None = None, zero_gps: bool = False) -> bytes:
    """A hand-made APP1 Exif segment: Orientation tag and/or a GPS IFD at (0, 0)."""
    ifd0 = [] if orientation is None else [(0x0112, 3, 1, struct.pack("<H", orientation))]
    if zero_gps:
        zero = struct.pack("<II", 0, 1) * 3
        gps = [(1, 2, 2, b"N\0"), (2, 5, 3, zero), (3, 2, 2, b"E\0"), (4, 5, 3, zero)]
        first = _ifd(ifd0 + [(0x8825, 4, 1, b"\0\0\0\0")], 8)
        first = _ifd(ifd0 + [(0x8825, 4, 1, struct.pack("<I", 8 + len(first)))], 8)
        tiff = b"II*\0" + struct.pack("<I", 8) + first + _ifd(gps, 8 + len(first))
    else:
        tiff = b"II*\0" + struct.pack("<I", 8) + _ifd(ifd0, 8)
    body = b"Exif\0\0" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body


def _photo(src: str, dst: Path, size=(320, 240), exif_block: bytes | None = b"keep",
           gray: bool = False) -> Path:
    """A downscaled JPEG copy of a caliterra photo; by default with its original EXIF."""
    img = cv2.imread(str(CALITERRA / src), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    ok, enc = cv2.imencode(".jpg", cv2.resize(img, size, interpolation=cv2.INTER_AREA))
    assert ok
    enc = enc.tobytes()
    if exif_block == b"keep":
        exif_block = _exif_segment((CALITERRA / src).read_bytes())
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(enc[:2] + (exif_block or b"") + enc[2:])
    return dst


def _strip(d: Path, n: int, size=(320, 240)) -> list[str]:
    for name in STRIP[:n]:
        _photo(name, d / name, size)
    return STRIP[:n]


def _run(argv: list[str]) -> int:
    return cli.main([str(a) for a in argv])


def _one_line_error(capsys, argv: list) -> str:
    capsys.readouterr()  # drop the progress bars of earlier commands
    rc = _run(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


def _warnings(caplog) -> list[str]:
    msgs = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert all("\n" not in m for m in msgs), msgs
    return msgs


def _datasets(path: Path) -> dict[str, tuple[str, bytes, tuple]]:
    """Every dataset of an HDF5 file: name -> (dtype, raw bytes, attributes)."""
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                v = obj[()]
                out[name] = (str(v.dtype), np.ascontiguousarray(v).tobytes(),
                             tuple(sorted((k, str(a)) for k, a in obj.attrs.items())))
        f.visititems(visit)
    return out


# ---------------------------------------------------------------- bad input files

def test_bad_files_are_skipped_one_line_each_and_odd_formats_are_read(tmp_path, caplog):
    d = tmp_path / "images"
    good = _strip(d, 2)
    small = cv2.resize(cv2.imread(str(CALITERRA / STRIP[2])), (320, 240))
    g = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
    cv2.imwrite(str(d / "png.png"), small)
    cv2.imwrite(str(d / "gray16.tif"), g.astype(np.uint16) * 64)      # 14-bit data, 16-bit file
    cv2.imwrite(str(d / "rgba.png"), np.dstack([small, np.full_like(g, 200)]))
    _photo(STRIP[3], d / "gray.jpg", gray=True)
    full = (d / STRIP[0]).read_bytes()
    (d / "truncated.jpg").write_bytes(full[:len(full) // 2])
    (d / "zero.jpg").write_bytes(b"")
    (d / "notes.jpg").write_text("not a photo, just text with an image extension\n")
    cv2.imwrite(str(d / "tiny.png"), g[:6, :6])                       # below one 8 px cell
    with caplog.at_level(logging.WARNING):
        assert _run(["extract", d, "-o", tmp_path / "f.h5", *SIFT]) == 0
    msgs = _warnings(caplog)
    for name, reason in (("truncated.jpg", "truncated JPEG"), ("zero.jpg", "empty file"),
                         ("notes.jpg", "not a decodable image"), ("tiny.png", "smaller than 8x8")):
        assert any(name in m and reason in m for m in msgs), (name, msgs)
    assert h5io.list_names(tmp_path / "f.h5") == sorted(
        good + ["gray.jpg", "gray16.tif", "png.png", "rgba.png"])
    for name in ("gray16.tif", "rgba.png", "gray.jpg", "png.png"):
        r = h5io.read_features(tmp_path / "f.h5", name)
        assert len(r["keypoints"]) > 20 and list(r["image_size"]) == [320, 240], name


def test_empty_folder_and_unwritable_outputs(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("x")
    for argv in (["extract", tmp_path / "empty", "-o", tmp_path / "f.h5", *SIFT],
                 ["pairs", tmp_path / "empty", "-o", tmp_path / "p.txt"],
                 ["reconstruct", tmp_path / "empty", "-o", tmp_path / "out"]):
        assert "no images" in _one_line_error(capsys, argv)
    d = tmp_path / "images"
    _strip(d, 2)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    # A path below a regular file cannot be created, whoever runs the test (root included).
    assert _run(["extract", d, "-o", tmp_path / "f.h5", *SIFT]) == 0
    assert _run(["pairs", d, "-o", tmp_path / "p.txt", "--strategy", "exhaustive"]) == 0
    for argv in (["extract", d, "-o", blocker / "f.h5", *SIFT],
                 ["pairs", d, "-o", blocker / "p.txt"],
                 ["match", "--features", tmp_path / "f.h5", "--pairs", tmp_path / "p.txt",
                  "-o", blocker / "m.h5"],
                 ["reconstruct", d, "-o", blocker / "out", "--features", "sift"]):
        assert "output" in _one_line_error(capsys, argv)
    if os.geteuid() != 0:  # permissions do not stop root
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            assert "writable" in _one_line_error(capsys, ["extract", d, "-o", ro / "f.h5", *SIFT])
        finally:
            ro.chmod(0o700)


def test_features_of_another_conf_are_not_mixed(tmp_path, capsys):
    d = tmp_path / "images"
    _strip(d, 2)
    assert _run(["extract", d, "-o", tmp_path / "f.h5", *SIFT]) == 0
    line = _one_line_error(capsys, ["extract", d, "-o", tmp_path / "f.h5", "--features", "orb",
                                    "--resize-max", "200", "--max-keypoints", "96"])
    assert "feats-sift-n96-r200" in line and "feats-orb-n96-r200" in line
    # A matches file made from sift features is not extended from orb features.
    assert _run(["pairs", d, "-o", tmp_path / "p.txt", "--strategy", "exhaustive"]) == 0
    assert _run(["match", "--features", tmp_path / "f.h5", "--pairs", tmp_path / "p.txt",
                 "-o", tmp_path / "m.h5"]) == 0
    assert _run(["extract", d, "-o", tmp_path / "g.h5", "--features", "orb",
                 "--resize-max", "200", "--max-keypoints", "96"]) == 0
    line = _one_line_error(capsys, ["match", "--features", tmp_path / "g.h5", "--pairs",
                                    tmp_path / "p.txt", "-o", tmp_path / "m.h5"])
    assert "feats-sift" in line and "feats-orb" in line


def test_features_of_other_weights_or_library_are_not_mixed(tmp_path, capsys, monkeypatch):
    """Same conf name, other weights or library release (an upgrade): the file is not extended."""
    from drkf_sfm.features.extractors.sift import SIFT as SiftExtractor
    d = tmp_path / "images"
    _strip(d, 2)
    assert _run(["extract", d, "-o", tmp_path / "f.h5", *SIFT]) == 0
    monkeypatch.setattr(SiftExtractor, "version", classmethod(lambda cls, conf: "cv99.0.0"))
    line = _one_line_error(capsys, ["extract", d, "-o", tmp_path / "f.h5", *SIFT])
    assert "model.version: cv" in line and "-> cv99.0.0" in line and "--overwrite" in line


def test_exif_orientation_is_ignored_consistently_with_colmap(tmp_path, caplog):
    """Orientation 6 (rotate 90 deg on display): extraction and COLMAP both keep the raw frame."""
    d = tmp_path / "images"
    _strip(d, 2)
    rotated = _photo(STRIP[2], d / "rotated.jpg", exif_block=_app1(orientation=6))
    assert exif.read_exif(rotated)["Orientation"] == 6
    assert cv2.imread(str(rotated)).shape[:2] == (320, 240)   # OpenCV would rotate by default
    _photo(STRIP[3], d / "no_exif.jpg", exif_block=None)        # no focal length at all
    assert _run(["extract", d, "-o", tmp_path / "f.h5", *SIFT]) == 0
    r = h5io.read_features(tmp_path / "f.h5", "rotated.jpg")
    assert list(r["image_size"]) == [320, 240]
    assert r["keypoints"][:, 0].max() > 240                    # x spans the raw 320 px width
    pairs_mod.main(d, tmp_path / "p.txt", strategy="exhaustive")
    assert _run(["match", "--features", tmp_path / "f.h5", "--pairs", tmp_path / "p.txt",
                 "-o", tmp_path / "m.h5"]) == 0
    with caplog.at_level(logging.WARNING):
        database.import_features(d, tmp_path / "d.db", tmp_path / "f.h5", tmp_path / "m.h5",
                                 tmp_path / "p.txt", camera_mode="per-image")
    assert any("no_exif.jpg" in m and "no focal length" in m for m in _warnings(caplog))
    with pycolmap.Database.open(str(tmp_path / "d.db")) as db:
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        images = db.read_all_images()
        assert len(images) == 4
        for im in images:
            size = h5io.read_features(tmp_path / "f.h5", im.name)["image_size"]
            cam = cams[im.camera_id]
            assert (cam.width, cam.height) == tuple(size), im.name
            kp = db.read_keypoints(im.image_id)
            assert kp[:, 0].max() < cam.width and kp[:, 1].max() < cam.height
        # pycolmap's own import agrees (its EXIF-orientation gravity aside).
    ref = tmp_path / "ref.db"
    pycolmap.Database.open(str(ref)).close()
    pycolmap.import_images(str(ref), str(d), image_names=["rotated.jpg"])
    with pycolmap.Database.open(str(ref)) as db:
        cam = db.read_all_cameras()[0]
        assert (cam.width, cam.height) == (320, 240)


def test_stale_exif_of_a_resized_photo_rescales_the_focal_prior(tmp_path):
    # Caliterra's EXIF describes its 1600x1200 files; a 320x240 copy keeps that EXIF.
    p = exif.camera_prior(_photo(STRIP[0], tmp_path / "small.jpg"))
    full = exif.camera_prior(CALITERRA / STRIP[0])
    assert p.rescaled and (p.width, p.height) == (320, 240)
    assert p.focal == pytest.approx(full.focal * 0.2, rel=1e-3)


def test_missing_zero_and_partial_gps(tmp_path, caplog):
    d = tmp_path / "images"
    with_gps = _strip(d, 4)
    _photo(STRIP[4], d / "no_exif.jpg", exif_block=None)
    _photo(STRIP[5], d / "zero_gps.jpg", exif_block=_app1(zero_gps=True))
    assert exif.read_gps(d / "zero_gps.jpg") is None
    with caplog.at_level(logging.WARNING):
        assert _run(["pairs", d, "-o", tmp_path / "p.txt", "--num-neighbors", "1"]) == 0
    assert any("2 of 6 images have no GPS" in m for m in _warnings(caplog))
    ps = {frozenset(p) for p in pairs_mod.read_pairs(tmp_path / "p.txt")}
    for lost in ("no_exif.jpg", "zero_gps.jpg"):   # paired with everyone
        assert sum(lost in p for p in ps) == 5
    # The located ones keep GPS pairing (1 neighbour each), not an exhaustive fallback.
    located = [p for p in ps if p <= set(with_gps)]
    assert 2 <= len(located) < 6


def test_spaces_non_ascii_and_duplicate_names_in_subfolders(tmp_path, caplog):
    d = tmp_path / "Flug 3 – Überflug" / "photos"
    names = ["a/IMG_0001.jpg", "b/IMG_0001.jpg", "Straße 7.jpg", "it's here.jpg"]
    for src, n in zip(STRIP, names):
        _photo(src, d / n)
    _photo(STRIP[4], d / "a-IMG_0001.jpg")   # collides with a/IMG_0001.jpg in pair keys
    out = tmp_path / "out dir"
    assert _run(["extract", d, "-o", out / "f.h5", *SIFT]) == 0
    assert h5io.list_names(out / "f.h5") == sorted(names + ["a-IMG_0001.jpg"])
    assert _run(["pairs", d, "-o", out / "p.txt", "--strategy", "exhaustive"]) == 0
    assert "'Straße 7.jpg'" in (out / "p.txt").read_text(encoding="utf-8")
    ps = pairs_mod.read_pairs(out / "p.txt")
    assert len(ps) == 10 and {n for p in ps for n in p} == set(names) | {"a-IMG_0001.jpg"}
    with caplog.at_level(logging.WARNING):
        assert _run(["match", "--features", out / "f.h5", "--pairs", out / "p.txt",
                     "-o", out / "m.h5"]) == 0
    assert any("a/IMG_0001.jpg" in m and "a-IMG_0001.jpg" in m for m in _warnings(caplog))
    for a, b in ps:
        if "a/IMG_0001.jpg" not in (a, b):
            assert h5io.has_pair(out / "m.h5", a, b), (a, b)
    database.import_features(d, out / "d.db", out / "f.h5", out / "m.h5", out / "p.txt")
    with pycolmap.Database.open(str(out / "d.db")) as db:
        assert {im.name for im in db.read_all_images()} == set(names) | {"a-IMG_0001.jpg"}
        assert db.num_matched_image_pairs() == 6     # the 4 pairs of a/IMG_0001.jpg left out


LARGE_RSS = r"""
import resource, sys
from drkf_sfm.cli import main
rss = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024
assert main(["extract", sys.argv[1], "-o", sys.argv[3], "--features", "sift",
             "--resize-max", "400", "--max-keypoints", "64"]) == 0
before = rss()
assert main(["extract", sys.argv[2], "-o", sys.argv[4], "--features", "sift",
             "--resize-max", "400", "--max-keypoints", "64"]) == 0
print(before, rss())
"""


def test_a_very_large_jpeg_is_decoded_reduced_with_bounded_memory(tmp_path):
    small, large = tmp_path / "small", tmp_path / "large"
    _photo(STRIP[0], small / "a.jpg", (400, 300))
    img = cv2.resize(cv2.imread(str(CALITERRA / STRIP[0]), cv2.IMREAD_GRAYSCALE), (12000, 9000),
                     interpolation=cv2.INTER_LINEAR)
    large.mkdir()
    assert cv2.imwrite(str(large / "huge.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    del img
    proc = subprocess.run([sys.executable, "-c", LARGE_RSS, small, large,
                           tmp_path / "s.h5", tmp_path / "l.h5"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    before, after = map(int, proc.stdout.split())
    # A full 12000x9000 decode alone is 108 MB (gray); the 1/8 decode is 1.7 MB.
    assert after - before < 60, (before, after)
    r = h5io.read_features(tmp_path / "l.h5", "huge.jpg")
    assert list(r["image_size"]) == [12000, 9000] and len(r["keypoints"]) == 64
    assert r["keypoints"][:, 0].max() > 6000           # mapped back to original pixels


# ---------------------------------------------------------------- interruption

# The real CLI, with each HDF5 item write slowed down so a signal lands part-way through.
SLOW_CLI = r"""
import signal, sys, time
from drkf_sfm.features import h5io
from drkf_sfm.cli import main
# Ctrl-C as in a terminal, also when the test runner was started in the background (which
# ignores SIGINT, and Python then installs no KeyboardInterrupt handler in its children)
signal.signal(signal.SIGINT, signal.default_int_handler)
fn = "write_features" if sys.argv[1] == "extract" else "write_matches"
real = getattr(h5io, fn)
def slow(*args, **kwargs):
    time.sleep(0.08)
    real(*args, **kwargs)
    print("wrote", flush=True)
setattr(h5io, fn, slow)
sys.exit(main(sys.argv[1:]))
"""


def _start_slow(argv: list) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", SLOW_CLI, *map(str, argv)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_items(proc: subprocess.Popen, n: int) -> None:
    for _ in range(n):
        line = proc.stdout.readline()
        assert line.strip() == "wrote", proc.stderr.read()[-2000:]


@pytest.fixture(scope="module")
def strip_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("strip") / "images"
    _strip(d, 8)
    return d


def test_sigkill_extract_and_match_then_resume_equals_an_uninterrupted_run(strip_dir, tmp_path):
    ref, run = tmp_path / "ref", tmp_path / "run"
    assert _run(["extract", strip_dir, "-o", ref / "f.h5", *SIFT]) == 0
    pairs_mod.main(strip_dir, tmp_path / "p.txt", strategy="exhaustive")   # 28 pairs
    assert _run(["match", "--features", ref / "f.h5", "--pairs", tmp_path / "p.txt",
                 "-o", ref / "m.h5"]) == 0

    proc = _start_slow(["extract", strip_dir, "-o", run / "f.h5", *SIFT])
    _wait_items(proc, 3)
    time.sleep(0.05)            # inside the next item
    proc.kill()
    proc.wait()
    partial = h5io.list_names(run / "f.h5")
    assert 3 <= len(partial) < 8
    assert _run(["extract", strip_dir, "-o", run / "f.h5", *SIFT]) == 0
    assert _datasets(run / "f.h5") == _datasets(ref / "f.h5")

    proc = _start_slow(["match", "--features", run / "f.h5", "--pairs", tmp_path / "p.txt",
                        "-o", run / "m.h5"])
    _wait_items(proc, 5)
    time.sleep(0.05)
    proc.kill()
    proc.wait()
    with h5py.File(run / "m.h5", "r") as f:   # opens without h5clear after SIGKILL
        assert 0 < len(f) <= 8
    assert _run(["match", "--features", run / "f.h5", "--pairs", tmp_path / "p.txt",
                 "-o", run / "m.h5"]) == 0
    assert _datasets(run / "m.h5") == _datasets(ref / "m.h5")
    assert not list(run.glob("*.corrupt-*"))


def test_ctrl_c_stops_cleanly_and_a_second_writer_is_refused(strip_dir, tmp_path, capsys):
    out = tmp_path / "f.h5"
    cli.build_parser()  # import the extractors (torch) now, not while the slow run finishes
    proc = _start_slow(["extract", strip_dir, "-o", out, *SIFT])
    try:
        _wait_items(proc, 2)
        # Same file, second run: HDF5's lock turns it away with a one-line message.
        line = _one_line_error(capsys, ["extract", strip_dir, "-o", out, *SIFT])
        assert "open in another process" in line
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert "interrupted" in err and "run the same command again" in err
    done = h5io.list_names(out)
    assert 2 <= len(done) < 8
    for name in done:
        assert len(h5io.read_features(out, name)["keypoints"]) > 0
    assert _run(["extract", strip_dir, "-o", out, *SIFT]) == 0
    assert len(h5io.list_names(out)) == 8


# ---------------------------------------------------------------- determinism

def test_same_inputs_give_identical_files_and_a_reproducible_model(strip_dir, tmp_path):
    """features.h5 / matches.h5 are byte-identical; mapping is reproducible with 1 thread.

    pycolmap seeds its RANSACs from ``random_seed``, but with several threads the order in
    which parallel work finishes changes the result slightly, so only num_threads=1 is
    reproducible (see docs/robustness.md).
    """
    names = STRIP[:5]
    results = []
    for run in ("a", "b"):
        o = tmp_path / run
        assert _run(["extract", strip_dir, "-o", o / "f.h5", "--features", "sift",
                     "--resize-max", "400", "--max-keypoints", "512"]) == 0
        pairs_mod.main(strip_dir, o / "p.txt", strategy="exhaustive", image_list=names)
        assert _run(["match", "--features", o / "f.h5", "--pairs", o / "p.txt",
                     "-o", o / "m.h5", "--ratio", "0.9"]) == 0
        database.import_features(strip_dir, o / "d.db", o / "f.h5", o / "m.h5", o / "p.txt",
                                 camera_mode="single")
        rec = mapping.run_mapping(o / "d.db", strip_dir, o / "sparse" / "0", num_threads=1)
        assert rec is not None
        pts = np.array(sorted(p.xyz.tolist() for p in rec.points3D.values()))
        results.append((rec.num_reg_images(), rec.num_points3D(), pts))
    assert _datasets(tmp_path / "a" / "f.h5") == _datasets(tmp_path / "b" / "f.h5")
    assert _datasets(tmp_path / "a" / "m.h5") == _datasets(tmp_path / "b" / "m.h5")
    (ia, pa, xa), (ib, pb, xb) = results
    # 320x240 thumbnails: a small model (44 points with the default OPENCV camera)
    assert ia == ib >= 4 and pa == pb > 30
    np.testing.assert_allclose(xa, xb, atol=1e-6)


def test_reconstruct_goes_on_past_broken_files(strip_dir, tmp_path, caplog):
    """A zero-byte and a text 'photo' among good ones: left out, GPS pairing kept, model built."""
    d = tmp_path / "images"
    d.mkdir()
    for n in STRIP[:5]:
        shutil.copy(strip_dir / n, d / n)
    (d / "IMG_0000.jpg").write_bytes(b"")
    (d / "IMG_0001.jpg").write_text("oops")
    with caplog.at_level(logging.WARNING):
        rc = _run(["reconstruct", d, "-o", tmp_path / "out", "--features", "sift",
                   "--max-keypoints", "512", "--resize-max", "400", "--num-neighbors", "2"])
    assert rc == 0
    msgs = _warnings(caplog)
    assert any("IMG_0000.jpg" in m and "empty file" in m for m in msgs)
    assert any("2 of 7 images have no features" in m for m in msgs)
    assert not any("Falling back" in m for m in msgs)
    text = (tmp_path / "out" / "pairs.txt").read_text()
    assert "IMG_0000" not in text and "IMG_0001" not in text
    assert len(text.splitlines()) < 10                    # GPS neighbours, not exhaustive
    with pycolmap.Database.open(str(tmp_path / "out" / "database.db")) as db:
        assert db.num_images() == 5
