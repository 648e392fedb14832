"""End-to-end tests of ``drkf-sfm reconstruct`` on a real 8-image caliterra subset, and CLI errors."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pycolmap
import pytest

from drkf_sfm import cli
from drkf_sfm.errors import UserError
from drkf_sfm.sfm import database, mapping, output_folder, reconstruct

from conftest import CALITERRA  # noqa: E402  (../shared beside the repository)
from conftest import CALITERRA_SUBSET as SUBSET  # noqa: E402
from conftest import RECON_FEATURES as FEATURES  # noqa: E402  (the default features)
from conftest import RECON_MAX_KEYPOINTS as MAX_KEYPOINTS  # noqa: E402
pytestmark = pytest.mark.skipif(not CALITERRA.is_dir(), reason="caliterra dataset not present")


def _copy(names: list[str], dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for n in names:
        shutil.copy(CALITERRA / n, dst / n)
    return dst


@pytest.fixture(scope="module")
def run(caliterra_recon):
    """One full reconstruction shared by the tests below (the expensive part; built once per
    session in conftest, test_export reads the same one)."""
    return caliterra_recon


def test_end_to_end_registers_all_images_and_georegisters(run):
    rec, out = run["rec"], run["out"]
    assert rec is not None
    assert rec.num_reg_images() == len(SUBSET)
    assert rec.compute_mean_reprojection_error() < 1.5
    assert rec.num_points3D() > 200
    for f in ("features.h5", "pairs.txt", "matches.h5", "database.db", "points.ply",
              "report.json", "overview.png"):
        assert (out / f).is_file(), f
    assert mapping.is_complete(out / "sparse" / "0")
    assert run["seconds"] < 180

    report = json.loads((out / "report.json").read_text())
    assert report["images"] == report["registered"] == len(SUBSET)
    assert report["mean_reprojection_error_px"] < 1.5
    assert report["mean_track_length"] > 2.0
    geo = report["georegistration"]
    assert geo["registered"], geo["reason"]
    assert "ENU" in geo["crs"] and "WGS84" in geo["crs"]
    assert geo["origin"]["lat"] == pytest.approx(30.171, abs=0.01)
    assert geo["origin"]["lon"] == pytest.approx(-98.090, abs=0.01)
    res = report["gps_residuals"]
    assert res["horizontal_m"]["median"] < 30.0
    assert res["vertical_m"]["median"] < 30.0
    assert set(res["horizontal_m"]) == {"median", "mean", "max"}
    for stage in ("extract", "pairs", "match", "import", "map", "georef", "report"):
        assert stage in report["timings_s"]

    # The model on disk is the geo-registered one: metric, camera heights plausible.
    disk = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    z = [im.projection_center()[2] for im in disk.images.values()]
    assert max(z) - min(z) < 40.0   # one flight height, not an arbitrary-scale frame
    # Nadir survey: every camera looks down in ENU.
    assert all(im.viewing_direction()[2] < -0.8 for im in disk.images.values())


def test_rerun_skips_finished_stages(run, monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("a finished stage ran again")

    from drkf_sfm.features import extract
    from drkf_sfm.matching import match
    monkeypatch.setattr(extract, "main", fail)
    monkeypatch.setattr(match, "main", fail)
    monkeypatch.setattr(database, "import_features", fail)
    monkeypatch.setattr(mapping, "run_mapping", fail)
    first = json.loads((run["out"] / "report.json").read_text())["timings_s"]
    rec = reconstruct.run(run["images"], run["out"], features=FEATURES, pairs="gps",
                           num_neighbors=7, max_keypoints=MAX_KEYPOINTS, device="cpu")
    assert rec.num_reg_images() == len(SUBSET)
    again = json.loads((run["out"] / "report.json").read_text())
    # skipped stages keep the time they took when they ran
    assert set(again["resumed_stages"]) == {"extract", "pairs", "match", "import", "map"}
    for stage in again["resumed_stages"]:
        assert again["timings_s"][stage] == first[stage] and first[stage] >= 0
    assert again["georegistration"]["registered"]


def test_rerun_with_other_feature_settings_is_refused(run):
    with pytest.raises(UserError, match="--overwrite"):
        reconstruct.run(run["images"], run["out"], features=FEATURES,
                         max_keypoints=MAX_KEYPOINTS // 2)


def test_rerun_with_other_weights_is_refused(run, tmp_path):
    """Same conf name, other weights (an upgraded package): the old features must not be mixed
    with new ones."""
    import json
    state = json.loads((run["out"] / "state.json").read_text())
    assert state["settings"]["feature_fingerprint"].startswith(f"{FEATURES}-n2048-")
    copy = tmp_path / "out"
    shutil.copytree(run["out"], copy)
    state["settings"]["feature_fingerprint"] = f"{FEATURES}-n2048-x1-0123456789"
    (copy / "state.json").write_text(json.dumps(state))
    with pytest.raises(UserError, match="feature_fingerprint"):
        reconstruct.run(run["images"], copy, features=FEATURES, max_keypoints=MAX_KEYPOINTS)


def test_map_command_rebuilds_model_from_database(run, tmp_path):
    out = tmp_path / "mapped"
    code = cli.main(["map", str(run["images"]), "--database", str(run["out"] / "database.db"),
                     "--output", str(out)])
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert report["registered"] == len(SUBSET)
    assert report["georegistration"]["registered"]


def test_second_concurrent_run_is_stopped_by_the_lock(run):
    with output_folder.output_lock(run["out"]):
        code = subprocess.run(
            [sys.executable, "-m", "drkf_sfm.cli", "reconstruct", str(run["images"]),
             "--output", str(run["out"]), "--features", FEATURES],
            capture_output=True, text=True, timeout=120)
    assert code.returncode == 2
    assert "another drkf-sfm run" in code.stderr
    assert "Traceback" not in code.stderr


def test_images_without_gps_give_an_unregistered_model(tmp_path):
    # Re-encoded without EXIF: no GPS, no focal tags.
    images = tmp_path / "nogps"
    images.mkdir()
    for n in SUBSET[:5]:
        cv2.imwrite(str(images / n), cv2.imread(str(CALITERRA / n)))
    out = tmp_path / "out"
    rec = reconstruct.run(images, out, features=FEATURES, pairs="gps",
                           max_keypoints=1024, device="cpu")
    assert rec is not None and rec.num_reg_images() >= 4
    report = json.loads((out / "report.json").read_text())
    assert not report["georegistration"]["registered"]
    assert report["gps_residuals"] == {}
    assert len((out / "pairs.txt").read_text().split("\n")) - 1 == 10   # exhaustive fallback
    with pycolmap.Database.open(str(out / "database.db")) as db:
        assert db.num_pose_priors() == 0


# ---------------------------------------------------------------- CLI errors
def _cli_error(argv: list[str], capsys) -> str:
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    return err


def test_cli_missing_folder(tmp_path, capsys):
    err = _cli_error(["reconstruct", str(tmp_path / "nope"), "--output", str(tmp_path / "o")],
                     capsys)
    assert "does not exist" in err


def test_cli_empty_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no photos here")
    err = _cli_error(["reconstruct", str(tmp_path / "empty"), "--output", str(tmp_path / "o")],
                     capsys)
    assert "no images" in err


def test_cli_unknown_matcher_fails_before_any_work(tmp_path, capsys):
    images = _copy(SUBSET[:2], tmp_path / "images")
    err = _cli_error(["reconstruct", str(images), "--output", str(tmp_path / "o"),
                      "--matcher", "no-such-matcher"], capsys)
    assert "no-such-matcher" in err
    assert not (tmp_path / "o" / "features.h5").exists()


def test_cli_unwritable_output(tmp_path, capsys):
    images = _copy(SUBSET[:1], tmp_path / "images")
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    # below a regular file: cannot be created, whoever runs the test (root included)
    err = _cli_error(["reconstruct", str(images), "--output", str(blocker / "out")], capsys)
    assert "output" in err
    if os.geteuid() != 0:   # permissions do not stop root
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            err = _cli_error(["reconstruct", str(images), "--output", str(ro / "out")], capsys)
            assert "output" in err
        finally:
            ro.chmod(0o700)


def test_cli_process_prints_one_line_without_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "drkf_sfm.cli", "reconstruct",
                           str(tmp_path / "missing"), "--output", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
