"""Training recipe: smoke run, exact resume, distillation loss, data ground truth."""

import json

import numpy as np
import pytest
import torch

from drkf_sfm.models import MOFA, build_model, load_model, save_model
from drkf_sfm.train.data import HomographyPairs
from drkf_sfm.train.loop import TrainConfig, Trainer, train
from drkf_sfm.train.losses import distillation_loss, warp_points

torch.set_num_threads(1)


def tiny_images(n=3, size=200, seed=0):
    """Blobs on a gradient: texture at several scales, not rotation symmetric."""
    rng = np.random.default_rng(seed)
    import cv2
    out = []
    for _ in range(n):
        img = np.zeros((size, size), np.float32)
        for _ in range(60):
            c = rng.integers(0, size, 2)
            cv2.circle(img, (int(c[0]), int(c[1])), int(rng.integers(2, 12)), float(rng.uniform(0.2, 1)), -1)
        img = cv2.GaussianBlur(img, (0, 0), 1.0) + np.linspace(0, 0.3, size)[None]
        out.append((np.clip(img, 0, 1) * 255).astype(np.uint8))
    return out


def make_trainer(tmp_path, stage="base", **kw):
    cfg = TrainConfig(stage=stage, output=str(tmp_path / stage), iterations=20, batch_size=2, crop=64,
                      threads=1, checkpoint_every=10, **kw)
    return Trainer(cfg, images=tiny_images())


def test_pairs_ground_truth_homography():
    """The stored H maps view-0 content onto view-1 content (bright blob centroid test)."""
    img = np.zeros((300, 300), np.uint8)
    img[140:150, 170:180] = 255
    data = HomographyPairs([img], crop=128, seed=3, base_scale=(0.8, 0.9))
    for i in range(10):
        v0, v1, H, m0, m1 = data[i][:5]
        a, b = v0[0].numpy(), v1[0].numpy()
        if a.max() < 0.6 or b.max() < 0.6:
            continue
        ya, xa = np.nonzero(a > 0.5 * a.max())
        yb, xb = np.nonzero(b > 0.5 * b.max())
        pa = torch.tensor([[[xa.mean(), ya.mean()]]], dtype=torch.float32)
        pb = warp_points(H[None], pa)[0, 0].numpy()
        assert np.linalg.norm(pb - [xb.mean(), yb.mean()]) < 2.5
        break
    else:
        pytest.fail("no sample kept the blob in both views")


def test_smoke_loss_decreases(tmp_path):
    tr = make_trainer(tmp_path)
    with torch.no_grad():
        before = tr.losses(0)["total"].item()
    for _ in range(20):
        tr.step_idx = 0  # the same batch every step: the loss must go down
        tr.step()
    with torch.no_grad():
        after = tr.losses(0)["total"].item()
    assert after < 0.9 * before, (before, after)


def test_resume_gives_identical_next_losses(tmp_path):
    a = make_trainer(tmp_path)
    for _ in range(3):
        a.step()
    torch.save(a.state(), tmp_path / "ckpt.pt")
    next_a = a.step()
    b = make_trainer(tmp_path)
    b.load_state(torch.load(tmp_path / "ckpt.pt", weights_only=False))
    next_b = b.step()
    assert next_a == next_b


def test_train_writes_checkpoint_log_and_deployed_model(tmp_path):
    cfg = TrainConfig(stage="rkf", output=str(tmp_path / "rkf"), iterations=12, batch_size=2, crop=64,
                      threads=1, checkpoint_every=6)
    path = train(cfg, images=tiny_images(), progress=False)
    assert (tmp_path / "rkf" / "checkpoint.pt").exists() and (tmp_path / "rkf" / "losses.png").exists()
    rows = (tmp_path / "rkf" / "log.csv").read_text().strip().splitlines()
    assert len(rows) == 13
    from drkf_sfm.models import load_model
    model = load_model(str(path))
    assert model.cfg.variant == "base"  # deployed: plain convolutions
    # a second call resumes from the finished checkpoint and does no more steps
    train(cfg, images=tiny_images(), progress=False)
    assert len((tmp_path / "rkf" / "log.csv").read_text().strip().splitlines()) == 13


def test_distillation_zero_when_student_equals_teacher():
    model = build_model("base").eval()
    x = torch.rand(2, 1, 48, 56)
    with torch.no_grad():
        out = model.dense(x)
        d, s = distillation_loss(out, out)
        assert d.item() == 0 and abs(s.item()) < 1e-6
        other = build_model("base").eval().dense(x)
        d2, s2 = distillation_loss(other, out)
    assert d2.item() > 0.01 and s2.item() > 1e-4


def test_distilled_stage_runs_with_mofa_teacher(tmp_path):
    base = build_model("base")
    for m in base.modules():  # batch norm statistics a trained network would have
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    teacher = save_model(base, tmp_path / "teacher.pt")
    tr = make_trainer(tmp_path, stage="drkf", teacher=str(teacher))
    assert isinstance(tr.teacher, MOFA)
    # the live teacher runs the inference copy (batch norm folded): the same maps as MOFA over
    # the network as saved
    x = torch.rand(1, 1, 64, 96)
    with torch.no_grad():
        folded, plain = tr.teacher.dense(x), MOFA(load_model(str(teacher)), 4).dense(x)
    for key in ("scores", "descriptors"):
        torch.testing.assert_close(folded[key], plain[key], atol=1e-5, rtol=0)
    terms = tr.step()
    assert terms["dis_desc"] > 0 and np.isfinite(terms["total"])


def test_init_from_trained_weights_starts_as_that_network(tmp_path):
    """Students start exactly as the base (RKF branches (1,0,..), new detector branch silent)."""
    full = build_model("base").eval()
    plain = build_model("base", fine_detector=False).eval()
    x = torch.rand(1, 1, 64, 64)
    for stage, base, extra in (("drkf", full, {}), ("base", plain, {"fine_detector": True})):
        path = save_model(base, tmp_path / f"{stage}-init.pt")
        if stage == "drkf":
            extra["teacher"] = str(path)
        tr = make_trainer(tmp_path / stage, stage=stage, init=str(path), **extra)
        with torch.no_grad():
            a, b = tr.model.eval().dense(x), base.dense(x)
        torch.testing.assert_close(a["descriptors"], b["descriptors"], atol=1e-6, rtol=0)
        torch.testing.assert_close(a["scores"], b["scores"], atol=1e-6, rtol=0)


def _blob_scores(centres, h=64, w=64, sigma=1.0):
    ys, xs = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    s = torch.zeros(h, w)
    for cx, cy in centres:
        s = torch.maximum(s, torch.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * sigma ** 2)))
    return s[None, None]


def test_localization_loss_measures_subpixel_disagreement():
    from drkf_sfm.train.losses import localization_loss
    rng = np.random.default_rng(0)
    centres = rng.uniform(10, 44, (12, 2))
    H = torch.tensor([[[1.0, 0, 5], [0, 1, 3], [0, 0, 1]]])  # integer shift
    mask = torch.ones(1, 1, 64, 64)
    s0 = _blob_scores(centres)
    agree = localization_loss({"scores": s0}, {"scores": _blob_scores(centres + [5, 3])}, H, mask, mask)
    assert agree.item() < 1e-4
    shifted = _blob_scores(centres + [5.6, 3.0]).requires_grad_(True)
    off = localization_loss({"scores": s0}, {"scores": shifted}, H, mask, mask)
    assert 0.2 < off.item() < 1.0  # soft-argmax under-reads a 0.6 px shift, but sees it
    off.backward()
    assert shifted.grad.abs().sum() > 0
    # a peak that is not re-detected (nothing within LOC_MAX_PX) pulls on nothing
    grid = np.array([[x, y] for x in range(12, 50, 12) for y in range(12, 50, 12)], float)
    far = localization_loss({"scores": _blob_scores(grid)}, {"scores": _blob_scores(grid + [11, 3])},
                            H, mask, mask)
    assert far.item() == 0.0


def test_localization_term_in_training(tmp_path):
    tr = make_trainer(tmp_path, w_loc=1.0)
    terms = tr.step()
    assert "loc" in terms and np.isfinite(terms["loc"])


def test_validation_metric_takes_several_thresholds():
    from drkf_sfm.train.validate import keypoint_mma
    torch.manual_seed(0)
    model = build_model("base").eval()
    imgs = tiny_images(2, size=260)
    kw = dict(n_pairs=2, crop=128, max_keypoints=64)
    both = keypoint_mma(model, imgs, threshold=(1.0, 8.0), **kw)
    assert both == (keypoint_mma(model, imgs, threshold=1.0, **kw),
                    keypoint_mma(model, imgs, threshold=8.0, **kw))
    assert 0.0 <= both[0] <= both[1] <= 1.0


def test_v3_continues_from_the_shipped_weights_and_resumes_that_run(tmp_path, monkeypatch):
    """--from-shipped starts from a frozen copy of what ships, counts on from its step, resumes
    its own unfinished run after it has shipped, and starts anew once that run is finished."""
    from conftest import load_pipeline

    v3 = load_pipeline("train_drkf_v3")
    weights = tmp_path / "weights"
    weights.mkdir()
    monkeypatch.setattr(v3, "WEIGHTS_DIR", weights)

    def ship(step: int, payload: bytes) -> None:
        (weights / "drkf-v3.pt").write_bytes(payload)
        card = {"weights": {"drkf-v3": {"step": step, "validation": {"kp_mma3_rotated": 0.5}}}}
        (weights / "MODEL_CARD.json").write_text(json.dumps(card))

    runs = tmp_path / "runs"
    with pytest.raises(SystemExit):  # nothing ships yet
        v3.continue_from_shipped(runs, iterations=100)
    ship(1500, b"step 1500")
    run, init, start, label = v3.continue_from_shipped(runs, iterations=100)
    assert (run, start) == ("drkf-v3-from-1500", 1500) and "1500" in label
    assert init.read_bytes() == b"step 1500"
    ship(1550, b"step 1550")  # the continued run shipped part-way, then was interrupted
    (runs / run).mkdir()
    torch.save({"step": 50}, runs / run / "checkpoint.pt")
    again = v3.continue_from_shipped(runs, iterations=100)
    assert again[:3] == (run, init, 1500) and init.read_bytes() == b"step 1500"
    torch.save({"step": 100}, runs / run / "checkpoint.pt")  # finished: continue from what ships now
    run2, init2, start2, _ = v3.continue_from_shipped(runs, iterations=100)
    assert (run2, start2) == ("drkf-v3-from-1550", 1550) and init2.read_bytes() == b"step 1550"


def _shipped_v3(tmp_path, monkeypatch):
    """train_drkf_v3 with an untrained point-head network shipped as drkf-v3 step 3000 in a
    temporary weights folder: the pipeline, that folder, the network and its card."""
    from conftest import load_pipeline

    from drkf_sfm.models import build_model, save_model

    v3 = load_pipeline("train_drkf_v3")
    weights = tmp_path / "weights"
    weights.mkdir()
    monkeypatch.setattr(v3, "WEIGHTS_DIR", weights)
    shipped = build_model("base", desc_head="point")
    save_model(shipped, weights / "drkf-v3.pt", {"step": 3000})
    card = {"weights": {"drkf-v3": {"step": 3000, "validation": {"kp_mma3_rotated": 0.5}}}}
    (weights / "MODEL_CARD.json").write_text(json.dumps(card))
    return v3, weights, shipped, card


def test_v3_widened_run_starts_from_the_shipped_network_widened_in_its_own_run(tmp_path, monkeypatch):
    """--from-shipped --widen 2: a frozen widened copy of what ships (same outputs, 2x channels),
    in its own run folder and record, so the 1x control beside it is not disturbed."""
    from drkf_sfm.models import load_model, save_model

    v3, weights, shipped, card = _shipped_v3(tmp_path, monkeypatch)
    runs = tmp_path / "runs"
    run, init, start, label = v3.continue_from_shipped(runs, iterations=100, widen_by=2)
    assert (run, start) == ("drkf-v3-x2-from-3000", 3000) and "widened 2x" in label
    assert (runs / "continued-x2.json").is_file() and not (runs / "continued.json").exists()
    wide = load_model(str(init))
    assert [c for c, _ in wide.cfg.stages] == [2 * c for c, _ in shipped.cfg.stages]
    x = torch.rand(1, 1, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(wide.dense(x)["logits"], shipped.eval().dense(x)["logits"], atol=1e-5, rtol=0)
    assert v3.continue_from_shipped(runs, iterations=100)[0] == "drkf-v3-from-3000"
    # once the wide run has finished and drkf-v3-wide ships, the same call goes on training it
    (runs / run).mkdir()
    torch.save({"step": 100, "config": {"iterations": 100}}, runs / run / "checkpoint.pt")
    save_model(wide, weights / "drkf-v3-wide.pt", {"step": 3100})
    card["weights"]["drkf-v3-wide"] = {"step": 3100, "validation": {"kp_mma3_rotated": 0.6}}
    (weights / "MODEL_CARD.json").write_text(json.dumps(card))
    # a longer schedule asked of the finished run starts the next run; it does not redo that one
    run2, init2, start2, _ = v3.continue_from_shipped(runs, iterations=2000, widen_by=2)
    assert (run2, start2) == ("drkf-v3-wide-from-3100", 3100)
    assert init2.read_bytes() == (weights / "drkf-v3-wide.pt").read_bytes()


def test_v3_continued_with_a_wider_point_head_keeps_its_own_record(tmp_path, monkeypatch):
    """--from-shipped --point-hidden 512: the shipped network with a wider point head (the same
    function), in its own run and record beside the plain continued run."""
    from drkf_sfm.models import load_model, save_model

    v3, weights, shipped, card = _shipped_v3(tmp_path, monkeypatch)
    runs = tmp_path / "runs"
    run, init, start, label = v3.continue_from_shipped(runs, iterations=100, point_hidden=512)
    assert (run, start) == ("drkf-v3-h512-from-3000", 3000) and "point head 512" in label
    assert (runs / "continued-h512.json").is_file() and not (runs / "continued.json").exists()
    wide = load_model(str(init))
    assert wide.cfg.point_hidden == 512 and wide.cfg.stages == shipped.cfg.stages
    x, xy = torch.rand(1, 1, 64, 64), torch.rand(1, 20, 2) * 63
    with torch.no_grad():
        torch.testing.assert_close(wide.dense(x)["describe"](xy), shipped.eval().dense(x)["describe"](xy),
                                   atol=1e-6, rtol=0)
    assert v3.continue_from_shipped(runs, iterations=100)[0] == "drkf-v3-from-3000"
    # unfinished: the same call resumes it
    (runs / run).mkdir()
    torch.save({"step": 40, "config": {"iterations": 100}}, runs / run / "checkpoint.pt")
    assert v3.continue_from_shipped(runs, iterations=100, point_hidden=512)[0] == run


def test_v3_wide_ships_as_its_own_conf_only_once_it_beats_drkf_v3(tmp_path, monkeypatch):
    import argparse

    from conftest import load_pipeline

    from drkf_sfm.models import build_model

    v3 = load_pipeline("train_drkf_v3")
    weights, steerers = tmp_path / "weights", tmp_path / "steerers"
    weights.mkdir(), steerers.mkdir()
    monkeypatch.setattr(v3, "WEIGHTS_DIR", weights)
    monkeypatch.setattr(v3, "STEERERS_DIR", steerers)
    (steerers / "aliked-n16rot.npz").write_bytes(b"the steerer")
    (steerers / "aliked-n16rot.json").write_text("{}")
    card = {"weights": {"drkf-v3": {"step": 3000, "validation": {"kp_mma3_rotated": 0.6}}}}
    (weights / "MODEL_CARD.json").write_text(json.dumps(card))
    shipper = v3.Shipper(tmp_path / "run", [], dict(v3.RECIPES["cpu"]), argparse.Namespace(recipe="cpu", device="cpu"),
                         True, start=3000, init="drkf-v3 step 3000 widened 2x (continued)", name=v3.WIDE)
    model = build_model("base", desc_head="point")
    model.meta = {"config": {"stage": "drkf-peer"}}
    shipper.ship_if_better(model, 3500, {"kp_mma3_rotated": 0.55})  # behind drkf-v3: nothing ships
    assert not (weights / "drkf-v3-wide.pt").exists()
    shipper.ship_if_better(model, 3750, {"kp_mma3_rotated": 0.65})
    after = json.loads((weights / "MODEL_CARD.json").read_text())["weights"]
    assert after["drkf-v3"] == card["weights"]["drkf-v3"] and after["drkf-v3-wide"]["step"] == 3750
    assert (weights / "drkf-v3-wide.pt").is_file() and (steerers / "drkf-v3-wide.npz").read_bytes() == b"the steerer"
    assert v3.ship_bar(v3.WIDE) == 0.65
    # a continued wide run ships with the card still saying where the width came from
    shipper.init = "drkf-v3-wide step 3750 (continued)"
    shipper.ship_if_better(model, 4000, {"kp_mma3_rotated": 0.66})
    after = json.loads((weights / "MODEL_CARD.json").read_text())["weights"]["drkf-v3-wide"]
    assert after["step"] == 4000 and after["widened_from"] == "drkf-v3 step 3000 widened 2x (continued)"


def test_loader_workers_make_the_same_batches_as_the_loop(tmp_path):
    """Batches made ahead by worker processes are the loop's own, step by step, so a run with
    a loader trains on exactly the data of one without."""
    from drkf_sfm.train.data import batch
    from drkf_sfm.train.budget import StepBatches, batches

    tr = make_trainer(tmp_path, loader_workers=1)
    tr.step_idx = 5
    made = batches(tr)
    for step in (5, 6, 7):
        ahead, own = next(made), batch(tr.data, step, tr.cfg.batch_size)
        assert len(ahead) == len(own) and all(torch.equal(a, b) for a, b in zip(ahead, own))
    assert len(StepBatches(tr.data, 5, 20, 2)) == 15


def test_a_time_limited_mixed_precision_run_fits_its_schedule_and_resumes_it(tmp_path, monkeypatch):
    """The GPU recipe's loop, on the CPU: bfloat16 autocast, batches from a worker, and the
    schedule's length fitted to the time limit after the first iterations; a second call
    resumes that schedule instead of the recipe's."""
    import time as clock

    from drkf_sfm.train import budget

    monkeypatch.setattr(budget, "CALIBRATION_STEPS", 3)
    cfg = TrainConfig(stage="base", output=str(tmp_path / "gpu"), iterations=100_000, batch_size=2, crop=64,
                      threads=1, checkpoint_every=1000, amp=True, loader_workers=1, time_limit_s=4.0,
                      desc_head="point")
    t = clock.time()
    train(cfg, images=tiny_images(), progress=False)
    spent = clock.time() - t
    rows = (tmp_path / "gpu" / "log.csv").read_text().strip().splitlines()[1:]
    fitted = torch.load(tmp_path / "gpu" / "checkpoint.pt", weights_only=False)["config"]["iterations"]
    assert 3 < fitted < 100_000 and len(rows) == fitted
    # bfloat16 is emulated on most CPUs (about 1 s an iteration here): loose, the fit's
    # arithmetic is checked exactly below
    assert spent < 60, spent
    assert all(np.isfinite(float(r.split(",")[-1])) for r in rows)
    again = TrainConfig(**{**cfg.__dict__, "iterations": 100_000})
    train(again, images=tiny_images(), progress=False)
    assert len((tmp_path / "gpu" / "log.csv").read_text().strip().splitlines()) == fitted + 1


def test_fit_iterations_never_exceeds_the_recipe():
    from drkf_sfm.train.budget import fit_iterations

    cfg = TrainConfig(iterations=1000)
    assert fit_iterations(cfg, 0.1, 20, 50.0) == 20 + int(loop_safety() * 50.0 / 0.1)
    assert fit_iterations(cfg, 0.001, 20, 1e6) == 1000
    assert fit_iterations(cfg, 10.0, 20, -5.0) == 21


def loop_safety() -> float:
    from drkf_sfm.train.budget import TIME_SAFETY
    return TIME_SAFETY


def test_v3_recipes_are_valid_training_settings():
    """Every recipe of train_drkf_v3.py names only TrainConfig settings (besides its time budget),
    and cpu-fast differs from cpu only in its crop and the teacher points it distils."""
    from dataclasses import fields

    from conftest import load_pipeline

    from drkf_sfm.train.loop import TrainConfig

    v3 = load_pipeline("train_drkf_v3")
    known = {f.name for f in fields(TrainConfig)} | {"minutes"}
    for name, recipe in v3.RECIPES.items():
        assert set(recipe) <= known, name
    cpu, fast = v3.RECIPES["cpu"], v3.RECIPES["cpu-fast"]
    assert {k for k in cpu.keys() | fast.keys() if cpu.get(k) != fast.get(k)} == {"crop", "teacher_points"}
