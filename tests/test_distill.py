"""DRKF v2 distillation: stored teacher targets warped into training views, and their losses."""

import numpy as np
import pytest
import torch

from drkf_sfm.models import build_model
from drkf_sfm.train.distill_data import DistillPairs, local_scale, scale_matrix
from drkf_sfm.train.loop import TrainConfig, Trainer
from drkf_sfm.train.losses import keypoint_map, teacher_descriptor_loss, teacher_score_loss, warp_points
from drkf_sfm.train.teacher import TargetStore, level_image, rot90_points

from test_train import tiny_images

torch.set_num_threads(1)


def fake_targets(gray: np.ndarray, rng: np.random.Generator) -> dict:
    """Teacher-like targets: keypoints on a grid of the photo, each with its own descriptor
    (a function of its photo position, so the same point has the same descriptor in any view)."""
    h, w = gray.shape
    ys, xs = np.mgrid[6:h - 6:5, 6:w - 6:5]
    kp = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32) + 0.25
    desc = rng.normal(size=(len(kp), 128)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    scores = np.zeros((h, w), np.float16)
    scores[ys.ravel(), xs.ravel()] = 0.9
    return {"scores": scores, "keypoints": kp, "keypoint_scores": np.full(len(kp), 0.9, np.float32),
            "descriptors": desc.astype(np.float16)}


@pytest.fixture
def store(tmp_path):
    store = TargetStore(tmp_path / "teacher")
    rng = np.random.default_rng(0)
    images = tiny_images(2, size=240)
    for img in images:
        for s in (1.0, 0.6):
            store.save(img, s, fake_targets(level_image(img, s), rng))
    return images, store


def test_rot90_points_follow_torch_rot90():
    img = torch.arange(5 * 7).reshape(5, 7)
    pts = torch.tensor([[0, 0], [6, 4], [3, 1], [2, 3]])
    for k in range(5):
        turned = torch.rot90(img, k, dims=(-2, -1))
        q = rot90_points(pts.float(), k, 7, 5).long()
        assert [int(turned[y, x]) for x, y in q] == [int(img[y, x]) for x, y in pts]


def test_scale_matrix_and_local_scale():
    S = scale_matrix(0.5)
    # pixel edges map to pixel edges: photo pixel -0.5 -> level -0.5, 99.5 -> 49.5
    assert np.allclose(S @ [-0.5, 99.5, 1], [-0.5, 49.5, 1])
    assert local_scale(np.diag([2.0, 2.0, 1.0]), np.array([10.0, 3.0])) == pytest.approx(2.0)


def test_targets_are_consistent_between_views(store):
    """The same teacher point, seen in both views, sits where H says and keeps its descriptor."""
    images, store = store
    data = DistillPairs(images, store, crop=96, seed=1, max_targets=400)
    checked = 0
    for i in range(6):
        s = data[i]
        H = s[2]
        kp0, d0, v0, kp1, d1, v1 = s[5], s[6], s[7], s[9], s[10], s[11]
        assert s[8].shape == (1, 96, 96) and v0.any()
        q = warp_points(H[None], kp0[v0][None])[0]
        dist = torch.cdist(q, kp1[v1])
        near = dist.min(1).values < 1e-2
        if near.sum() < 5:
            continue
        j = dist.argmin(1)[near]
        torch.testing.assert_close(d0[v0][near], d1[v1][j])
        checked += 1
    assert checked >= 2


def test_missing_targets_are_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="teacher_targets.py"):
        DistillPairs(tiny_images(1), TargetStore(tmp_path / "none"), crop=64)


def test_teacher_losses_are_zero_at_agreement():
    model = build_model("base", desc_head="point").eval()
    x = torch.rand(2, 1, 64, 64)
    with torch.no_grad():
        out = model.dense(x)
    kp = torch.rand(2, 30, 2) * 50 + 5
    valid = torch.ones(2, 30, dtype=torch.bool)
    valid[1, 20:] = False
    desc = out["describe"](kp).transpose(1, 2)
    assert teacher_descriptor_loss(out, kp, desc, valid).item() == pytest.approx(0, abs=1e-5)
    assert teacher_descriptor_loss(out, kp, -desc, valid).item() == pytest.approx(2, abs=1e-4)
    mask = torch.ones(2, 1, 64, 64)
    assert teacher_score_loss(out, out["scores"], mask).item() == pytest.approx(0, abs=1e-3)
    target = keypoint_map(kp, valid, (64, 64))
    assert target.sum().item() <= 50 and target.max().item() == 1


def test_peer_distillation_stage_trains(store, tmp_path):
    images, store = store
    cfg = TrainConfig(stage="drkf-peer", output=str(tmp_path / "run"), iterations=6, batch_size=2,
                      crop=64, threads=1, teacher_targets=str(store.root), desc_head="point", w_loc=1.0)
    tr = Trainer(cfg, images=images)
    with torch.no_grad():
        before = tr.losses(0)["dis_desc"].item()
    for _ in range(6):
        terms = tr.step()
    assert set(terms) >= {"desc", "rep", "det", "loc", "dis_desc", "dis_score", "total"}
    with torch.no_grad():
        after = tr.losses(0)["dis_desc"].item()
    assert after < before
