"""The auto camera model: SIMPLE_RADIAL for mapping, OPENCV only where it is safe."""

import json
import shutil

import pycolmap
import pytest

from drkf_sfm.sfm import camera_model, focal_trial

from conftest import add_tracks, copy_outputs  # noqa: E402


def _opencv(fx, fy, k1=0.0, k2=0.0, p1=0.0, p2=0.0):
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", fx, 1600, 1200)
    params = list(cam.params)
    params[1], params[4:] = fy, [k1, k2, p1, p2]
    cam.params = params
    return cam


def test_sanity_bounds():
    before = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 1160.0, 1600, 1200)
    assert camera_model.insane(before, _opencv(1165, 1163, -0.02, 0.01, 0.0015, 0.004)) is None
    assert "fx/fy" in camera_model.insane(before, _opencv(2638, 2964))
    assert "focal moved" in camera_model.insane(before, _opencv(2320, 2318))
    assert "radial" in camera_model.insane(before, _opencv(1160, 1160, -0.84, 34.6))
    assert "tangential" in camera_model.insane(before, _opencv(1160, 1160, p1=0.03))


def test_convert_keeps_focal_principal_point_and_k1():
    cam = pycolmap.Camera.create_from_model_name(3, "SIMPLE_RADIAL", 1160.0, 1600, 1200)
    cam.params = [1160.0, 801.0, 598.0, -0.03]
    new = camera_model.convert(cam, "OPENCV")
    assert new.model.name == "OPENCV" and new.camera_id == 3
    assert list(new.params) == pytest.approx([1160.0, 1160.0, 801.0, 598.0, -0.03, 0, 0, 0])


def test_refine_a_real_model(caliterra_recon):
    """The 8-photo real model: refining it never loses photos; whatever is kept says why, and an
    OPENCV result is sane and no worse."""
    rec = pycolmap.Reconstruction(str(caliterra_recon["out"] / "sparse" / "0"))
    report = json.loads((caliterra_recon["out"] / "report.json").read_text())
    assert report["camera_model"]["kept"] in ("SIMPLE_RADIAL", "OPENCV") and report["camera_model"]["reason"]
    simple = pycolmap.Reconstruction(rec)
    for cid, cam in list(simple.cameras.items()):
        if cam.model.name != "SIMPLE_RADIAL":
            simple.cameras[cid] = camera_model.convert(cam, "SIMPLE_RADIAL")
    kept, decision = camera_model.refine(simple)
    assert kept.num_reg_images() == rec.num_reg_images()
    if decision["kept"] == "OPENCV":
        errs = decision["reprojection_error_px"]
        assert errs["OPENCV"] <= errs["SIMPLE_RADIAL"]
        for cid, cam in kept.cameras.items():
            assert camera_model.insane(simple.cameras[cid], cam) is None
    # The early stop (FUNCTION_TOLERANCE) ends where Ceres' own stopping rule does.
    full = pycolmap.Reconstruction(simple)
    for cid, cam in simple.cameras.items():
        full.cameras[cid] = camera_model.convert(cam, "OPENCV")
    camera_model.adjust_lens(full, function_tolerance=0.0)
    tried = decision["reprojection_error_px"]["OPENCV"]
    assert abs(full.compute_mean_reprojection_error() - tried) < 2e-3


def test_too_few_photos_keep_simple_radial():
    rec = pycolmap.Reconstruction()
    kept, decision = camera_model.refine(rec)
    assert kept is rec and decision["kept"] == "SIMPLE_RADIAL" and "too few" in decision["reason"]
    # `drkf-sfm map` takes a database of any model: the report names the one mapped with
    rec.add_camera(pycolmap.Camera.create_from_model_name(1, "PINHOLE", 500.0, 640, 480))
    _, decision = camera_model.refine(rec)
    assert decision["mapped_with"] == decision["kept"] == "PINHOLE"


def test_focal_against_the_exif_prior(caliterra_recon, tmp_path):
    """The real model maps near its EXIF focal (no warning, in report.json); the same model
    with its focal squeezed to 0.3x, as a flat block can map, gets a warning naming the ratio,
    shown in the HTML report too."""
    from drkf_sfm.export import html_report, survey

    out = caliterra_recon["out"]
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    table, warnings = focal_trial.focal_against_prior(rec, out / "database.db")
    assert warnings == [] and table and all(0.9 < t["ratio"] < 1.1 for t in table.values())
    report = json.loads((out / "report.json").read_text())
    assert report["focal_vs_prior"] == table and "warnings" not in report

    squeezed = pycolmap.Reconstruction(rec)
    for cid, cam in list(squeezed.cameras.items()):
        cam.params = [p * 0.3 if name in ("f", "fx", "fy") else p
                      for name, p in zip(cam.params_info.split(", "), cam.params)]
        squeezed.cameras[cid] = cam
    table, warnings = focal_trial.focal_against_prior(squeezed, out / "database.db")
    assert len(warnings) == len(table) >= 1
    ratio = next(iter(table.values()))["ratio"]
    assert 0.25 < ratio < 0.35
    assert f"{ratio:.2f}x its EXIF prior" in warnings[0]
    assert "ba_refine_focal_length=false" in warnings[0]

    copy = copy_outputs(out, tmp_path / "o")
    rep = json.loads((copy / "report.json").read_text())
    rep["warnings"] = warnings
    (copy / "report.json").write_text(json.dumps(rep))
    page = html_report.build(survey.load(copy, image_dir=caliterra_recon["images"]))
    assert "Warning: camera" in page and f"{ratio:.2f}x its EXIF prior" in page


def test_a_wrong_exif_focal_is_mapped_again_with_the_focal_refined(caliterra_recon, tmp_path):
    """With --hold-focal and a prior 20 % too short, the lens refinement wants far more than
    an EXIF focal can be off: the photos are mapped again with the focal refined, as COLMAP
    does, and report.json says so. By default the focal is refined while mapping."""
    from drkf_sfm.sfm import exif, reconstruct

    out, images = caliterra_recon["out"], caliterra_recon["images"]
    report = json.loads((out / "report.json").read_text())
    assert report["mapping_focal"]["held"] is False and "--hold-focal" in report["mapping_focal"][
        "reason"]

    database = tmp_path / "database.db"
    shutil.copy(out / "database.db", database)
    with pycolmap.Database.open(str(database)) as db:
        cam = db.read_all_cameras()[0]
        prior = cam.mean_focal_length()
        cam.params = [p * 0.8 if name in ("f", "fx", "fy") else p
                      for name, p in zip(cam.params_info.split(", "), cam.params)]
        db.update_camera(cam)
    gps = {n: exif.read_gps(images / n) for n in sorted(p.name for p in images.iterdir())}
    # no time limit: both passes must run whatever the machine's load (the limit is tested apart)
    rec = reconstruct.map_and_register(database, images, tmp_path / "out", gps, camera_model="auto",
                                       hold_focal=True, time_limit_s=0)
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    note = report["mapping_focal"]
    assert note["held"] is False and "mapped again" in note["reason"], note
    assert note["first_try"]["focal_change"] > camera_model.MAX_HELD_FOCAL_CHANGE
    assert rec.num_reg_images() == len(list(images.iterdir()))
    # the second try finds the lens the real prior gives, not the wrong prior
    assert abs(next(iter(rec.cameras.values())).mean_focal_length() / prior - 1) < 0.1


def test_no_model_with_the_focal_held_is_mapped_again_refined(tmp_path):
    from drkf_sfm.sfm.stages import Stages

    stages, calls = Stages(tmp_path), []

    def map_once(options):  # as reconstruct's: times the stage, records mapping_focal
        calls.append(dict(options))
        with stages.timed("map"):
            held = not options.get("ba_refine_focal_length", False)
            stages.data["mapping_focal"] = {"held": held, "reason": "test"}
            return None if held else pycolmap.Reconstruction()

    rec = camera_model.map_and_refine(map_once, {}, stages)
    assert rec is not None and calls == [{}, {"ba_refine_focal_length": True}]
    assert stages.data["mapping_focal"]["held"] is False
    assert "no model" in stages.data["mapping_focal"]["reason"]
    assert stages.data["camera_model"]["kept"] == "SIMPLE_RADIAL"  # too few photos to refine
    # the user's own choice is never overridden
    calls.clear()
    assert camera_model.map_and_refine(map_once, {"ba_refine_focal_length": False}, stages) is None
    assert calls == [{"ba_refine_focal_length": False}]


def test_no_lens_refinement_once_the_map_stage_is_out_of_time(tmp_path, monkeypatch):
    from drkf_sfm.sfm.stages import Stages

    stages = Stages(tmp_path)
    mapped = pycolmap.Reconstruction()
    mapped.add_camera(pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.SIMPLE_RADIAL,
                                                           500.0, 640, 480))

    def map_once(options):
        with stages.timed("map"):
            stages.data["mapping_focal"] = {"held": False, "reason": "test"}
            return mapped

    def refine(*args, **kwargs):
        raise AssertionError("refined past the time limit")

    monkeypatch.setattr(camera_model, "refine", refine)
    assert camera_model.map_and_refine(map_once, {}, stages, out_of_time=lambda: True) is mapped
    decision = stages.data["camera_model"]
    assert decision["skipped"] and decision["kept"] == "SIMPLE_RADIAL"
    assert "time limit" in decision["reason"] and "camera_model" not in stages.timings


@pytest.fixture(scope="module")
def flat_block(tmp_path_factory):
    """40 simulated nadir photos of gently rolling ground, distortion-free (PINHOLE), mapped
    with the focal held at its exact EXIF prior."""
    from drkf_sfm.sfm import mapping, reconstruct
    from drkf_sfm.sim import SimConf, simulate

    root = tmp_path_factory.mktemp("flat")
    truth = simulate(SimConf(photos=40, texture="procedural", seed=5), root / "survey",
                     progress=False)
    images = root / "survey" / "images"
    reconstruct.run(images, root / "out", features="sift", max_keypoints=1024, resize_max=640,
                    num_neighbors=8, camera_model="PINHOLE", device="cpu")
    rec = mapping.run_mapping(root / "out" / "database.db", images, root / "held" / "sparse" / "0",
                              hold_focal=True)
    assert rec.num_reg_images() == 40
    return rec, truth


def test_an_unneeded_lens_is_not_kept_and_the_focal_does_not_slide(flat_block):
    """On a flat block OPENCV's terms trade against the focal: adjusted all at once the exact
    focal slides by several per cent for no lower error. The lens is fitted with the focal
    fixed first (``adjust_lens``), and kept only when it pays for itself (``MIN_LENS_GAIN``)."""
    from drkf_sfm.sim import pose_errors

    rec, truth = flat_block
    prior = rec.cameras[1].mean_focal_length()
    one = pycolmap.Reconstruction(rec)  # the refinement until now: one adjustment of everything
    one.cameras[1] = camera_model.convert(rec.cameras[1], "OPENCV")
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    opts.ceres.solver_options.function_tolerance = camera_model.FUNCTION_TOLERANCE
    pycolmap.bundle_adjustment(one, opts)
    assert abs(one.cameras[1].mean_focal_length() / prior - 1) > 0.02  # the hazard is real here
    two = pycolmap.Reconstruction(rec)
    two.cameras[1] = camera_model.convert(rec.cameras[1], "OPENCV")
    camera_model.adjust_lens(two)
    assert abs(two.cameras[1].mean_focal_length() / prior - 1) < 0.005
    assert abs(two.compute_mean_reprojection_error() - one.compute_mean_reprojection_error()) < 1e-3

    kept, decision = camera_model.refine(rec, focal_held=True)
    errs = decision["reprojection_error_px"]
    assert errs["OPENCV"] > errs["PINHOLE"] * (1 - camera_model.MIN_LENS_GAIN)
    assert decision["kept"] == "PINHOLE", decision
    assert kept.cameras[1].mean_focal_length() == prior
    assert pose_errors(kept, truth)["position_rel_altitude"]["median"] < 0.002


@pytest.fixture(scope="module")
def distorted_block(tmp_path_factory):
    """30 simulated photos through a barrel-distorting lens (the simulator's OPENCV camera),
    a SIMPLE_RADIAL database, mapped with the focal held and (a user's option) the radial term
    too, so that the whole lens is left to the refinement."""
    from drkf_sfm.sfm import mapping, reconstruct
    from drkf_sfm.sim import SimConf, simulate

    root = tmp_path_factory.mktemp("distorted")
    truth = simulate(SimConf(photos=30, texture="procedural", seed=3, camera="opencv"),
                     root / "survey", progress=False)
    images = root / "survey" / "images"
    reconstruct.run(images, root / "out", features="sift", max_keypoints=1024, resize_max=640,
                    num_neighbors=8, camera_model="SIMPLE_RADIAL", device="cpu")
    database = root / "out" / "database.db"
    with pycolmap.Database.open(str(database)) as db:
        prior = db.read_all_cameras()[0]
    rec = mapping.run_mapping(database, images, root / "held" / "sparse" / "0", hold_focal=True,
                              options={"ba_refine_extra_params": False})
    return rec, prior, truth, database, images


def test_the_lens_held_while_mapping_is_freed_by_the_refinement(distorted_block, monkeypatch):
    """A lens held while mapping (the focal at its EXIF prior, k at 0) is freed by the
    refinement: OPENCV when it is sane, else SIMPLE_RADIAL's own focal and k."""
    from drkf_sfm.sim import pose_errors

    rec, prior, truth, _, _ = distorted_block
    assert rec.num_reg_images() == 30
    cam = rec.cameras[prior.camera_id]
    assert list(cam.params) == list(prior.params)  # f at the EXIF prior, k = 0

    kept, decision = camera_model.refine(rec, focal_held=True)
    assert decision["kept"] == "OPENCV", decision
    assert kept.compute_mean_reprojection_error() < 0.9 * decision["reprojection_error_px"][
        "SIMPLE_RADIAL"]
    assert kept.cameras[prior.camera_id].params[4] < -0.02  # k1 of a barrel lens (truth -0.06)

    monkeypatch.setattr(camera_model, "MAX_TANGENTIAL", 0.0)  # OPENCV refused as implausible
    kept, decision = camera_model.refine(rec, focal_held=True)
    assert decision["kept"] == "SIMPLE_RADIAL" and "SIMPLE_RADIAL freed" in decision["tried"]
    assert "tangential" in decision["reason"], decision
    errs = decision["reprojection_error_px"]
    assert errs["SIMPLE_RADIAL freed"] < (1 - camera_model.MIN_LENS_GAIN) * errs["SIMPLE_RADIAL"]
    f, _, _, k = kept.cameras[prior.camera_id].params
    assert k < -0.02 and abs(f / prior.params[0] - 1) < camera_model.MAX_HELD_FOCAL_CHANGE
    assert kept.compute_mean_reprojection_error() == pytest.approx(errs["SIMPLE_RADIAL freed"],
                                                                   abs=1e-4)
    assert pose_errors(kept, truth)["position_rel_altitude"]["median"] < 0.01


def test_the_radial_term_stays_free_while_the_focal_is_held(distorted_block, tmp_path):
    """By default mapping holds the focal only: held at 0 too, a real lens's distortion
    misplaced oblique photos by 18 m (lewis; docs/results.md)."""
    from drkf_sfm.sfm import mapping

    _, prior, _, database, images = distorted_block
    rec = mapping.run_mapping(database, images, tmp_path / "sparse" / "0", hold_focal=True)
    f, _, _, k = rec.cameras[prior.camera_id].params
    assert f == prior.params[0] and k < -0.01  # a barrel lens (truth k1 -0.06)



def _block(focal: float, altitude: float, relief: float, tilt_deg: float,
           seed: int = 0, noise_px: float = 0.0) -> pycolmap.Reconstruction:
    """A 4 x 3 block of cameras ``altitude`` m over ground points, its observations exact for
    ``focal`` (plus Gaussian ``noise_px``); ``relief``: the ground's height range (m),
    ``tilt_deg``: each camera's tilt."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-70, 130, (3000, 2)), rng.uniform(0, relief, 3000)]
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", focal, 640, 480)
    rec.add_camera_with_trivial_rig(cam)
    obs = {}
    for i in range(12):
        c = np.array([30.0 * (i % 4), 30.0 * (i // 4), altitude])
        tilt = cv2.Rodrigues(np.radians(tilt_deg) * rng.normal(size=3))[0]
        R = tilt @ np.diag([1.0, -1.0, -1.0])
        uv = np.array(cam.img_from_cam(X @ R.T - R @ c))
        uv = uv + rng.normal(scale=noise_px, size=uv.shape) if noise_px else uv
        ok = np.flatnonzero((uv > 0).all(1) & (uv[:, 0] < 640) & (uv[:, 1] < 480))
        im = pycolmap.Image(name=f"{i}.jpg", camera_id=1, image_id=i + 1, points2D=pycolmap.Point2DList(
            [pycolmap.Point2D(xy) for xy in uv[ok]]))
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c))
        for j, p in enumerate(ok):
            obs.setdefault(int(p), []).append((i + 1, j))
    add_tracks(rec, X, obs)
    return rec


def test_a_focal_the_images_cannot_tell_goes_to_its_exif_prior():
    """Flat ground, nadir cameras: a 625 px camera at 125 m sees what a 500 px one sees at
    100 m, so a block mapped at 1.25x its EXIF focal reprojects as well at the prior, which is
    kept."""
    rec = _block(625.0, altitude=125.0, relief=0.0, tilt_deg=0.0)
    assert focal_trial.mean_error(rec) < 1e-6
    kept, decision = focal_trial.focal_at_prior(rec, {1: 500.0})
    assert decision["kept"] == "prior" and kept is not rec
    assert kept.cameras[1].mean_focal_length() == pytest.approx(500.0)
    assert focal_trial.mean_error(kept) < 1e-3
    # at its prior nothing is tried
    assert focal_trial.focal_at_prior(rec, {1: 625.0 * 1.0005}) == (rec, None)


def test_a_focal_a_few_per_cent_off_goes_to_its_prior_only_where_the_images_allow_it():
    """The likelihood-ratio test: over flat ground with 0.5 px of keypoint noise, a block
    mapped 3 % off its EXIF focal is as consistent with the prior (chi-square within its 95 %
    quantile), which is kept; with relief and tilt the images fix the focal, and a prior 3 % off
    is rejected."""
    flat = _block(515.0, altitude=103.0, relief=0.0, tilt_deg=0.0, noise_px=0.5)
    kept, decision = focal_trial.focal_at_prior(flat, {1: 500.0})
    assert decision["kept"] == "prior", decision["reason"]
    assert decision["chi2"] <= decision["chi2_limit"] == pytest.approx(3.841)
    assert kept.cameras[1].mean_focal_length() == pytest.approx(500.0)
    rough = _block(500.0, altitude=100.0, relief=40.0, tilt_deg=8.0, noise_px=0.5)
    kept, decision = focal_trial.focal_at_prior(rough, {1: 485.0})
    assert decision["kept"] == "mapped" and kept is rough, decision["reason"]
    assert decision["chi2"] > 10 * decision["chi2_limit"]


def test_a_diverged_adjustment_at_the_prior_keeps_the_mapped_focal(monkeypatch):
    """A broken model's adjustment at the prior can blow up (1e154 px on a simulated survey
    whose strips did not join): the mapped focal stays, and the report holds no NaN."""
    rec = _block(625.0, altitude=125.0, relief=0.0, tilt_deg=0.0)
    real = focal_trial.squared_residuals
    calls = []

    def blown(r):
        calls.append(1)
        sse, n = real(r)
        return (float("inf"), n) if len(calls) == 2 else (sse, n)  # the second is the held one

    monkeypatch.setattr(focal_trial, "squared_residuals", blown)
    kept, decision = focal_trial.focal_at_prior(rec, {1: 500.0})
    assert kept is rec and decision["kept"] == "mapped" and decision["chi2"] is None
    assert "diverged" in decision["reason"]
    json.dumps(decision, allow_nan=False)


def test_squared_residuals_and_chi2_quantiles():
    """The residuals of an exact block are zero and count two per observation; the quantile
    table and its Wilson-Hilferty extension meet."""
    rec = _block(500.0, altitude=100.0, relief=10.0, tilt_deg=2.0)
    sse, n = focal_trial.squared_residuals(rec)
    assert sse < 1e-12 and n == 2 * rec.compute_num_observations()
    assert focal_trial.chi2_95(1) == 3.841 and focal_trial.chi2_95(9) == pytest.approx(16.919, abs=0.05)


def test_a_wrong_prior_is_left_alone_where_the_images_tell_the_focal():
    """Relief and tilted views fix the focal: a prior 20 % off costs error and is not kept."""
    rec = _block(500.0, altitude=100.0, relief=40.0, tilt_deg=8.0)
    kept, decision = focal_trial.focal_at_prior(rec, {1: 400.0})
    assert decision["kept"] == "mapped" and kept is rec
    assert decision["error_at_prior_px"] > 1.5 * decision["error_mapped_px"] + 0.01
    assert rec.cameras[1].mean_focal_length() == pytest.approx(500.0)


def test_a_diverged_pose_adjustment_is_not_the_reference(flat_block, monkeypatch):
    """When adjusting poses and points ends far above the error as mapped (a point pushed onto
    a camera's plane: 1e150 px on a real 12-photo block), the lens trials are judged against
    the model as mapped and the report says so, instead of printing that error."""
    rec, _ = flat_block
    as_mapped = rec.compute_mean_reprojection_error()

    def diverge(r):
        centre = next(iter(r.images.values())).projection_center()
        for pid in list(r.point3D_ids())[:50]:
            r.points3D[pid].xyz = centre + [1e-9, 0, 0]
        r.update_point_3d_errors()

    monkeypatch.setattr(camera_model, "adjust_poses", diverge)
    kept, decision = camera_model.refine(rec, focal_held=True)
    assert "diverged" in decision["poses_adjustment"]
    assert decision["reprojection_error_px"]["PINHOLE"] == round(as_mapped, 4)
    assert "e+" not in decision["reason"] and kept.num_reg_images() == rec.num_reg_images()
