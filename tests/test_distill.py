"""DRKF v2 distillation: stored teacher targets warped into training views, and their losses."""

import numpy as np
import pytest
import torch

from drkf_sfm.models import build_model
from drkf_sfm.train.data import batch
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


def test_peer_losses_do_not_depend_on_empty_teacher_slots(store, tmp_path):
    """The trainer drops teacher slots no image of the batch fills (they only cost time): the
    same batch with extra empty slots gives the same losses and gradients."""
    images, store = store
    cfg = TrainConfig(stage="drkf-peer", output=str(tmp_path / "run"), iterations=2, batch_size=2,
                      crop=64, threads=1, teacher_targets=str(store.root), desc_head="point", w_loc=1.0)
    tr = Trainer(cfg, images=images)
    tr.model.eval()  # batch statistics would differ between the two passes' BN updates otherwise
    items = list(batch(tr.data, 0, 2))
    padded = list(items)
    for k in (5, 9):  # kp, desc, valid of each view: 7 empty slots more
        kp, desc, valid = items[k:k + 3]
        padded[k:k + 3] = [torch.cat([kp, torch.full((2, 7, 2), 30.0)], 1),
                           torch.cat([desc, torch.ones(2, 7, desc.shape[-1])], 1),
                           torch.cat([valid, torch.zeros(2, 7, dtype=torch.bool)], 1)]

    def run(batch_items):
        tr.model.zero_grad(set_to_none=True)
        terms = tr._peer_losses(*batch_items)
        terms["total"].backward()
        return ({k: v.item() for k, v in terms.items()},
                [p.grad.clone() for p in tr.model.parameters() if p.grad is not None])

    from drkf_sfm.train.loop import _filled

    for k in (5, 9):  # what reaches the point head is the same either way
        assert all(torch.equal(x, y) for x, y in zip(_filled(*items[k:k + 3]), _filled(*padded[k:k + 3])))
    (a, ga), (b, gb) = run(items), run(padded)
    assert a == pytest.approx(b, rel=1e-6, abs=1e-7)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-7)


# --- DRKF v3: the upright peer teacher, steered targets, the steered student -----------------

def test_local_rotation_is_counter_clockwise_as_displayed():
    from drkf_sfm.train.data import random_homography
    from drkf_sfm.train.distill_data import local_rotation_deg, turn_step

    w, h = 7, 5  # np.rot90 (counter-clockwise as displayed): (x, y) -> (y, w - 1 - x)
    R90 = np.array([[0, 1, 0], [-1, 0, w - 1], [0, 0, 1]], float)
    assert local_rotation_deg(R90, np.array([3.0, 2.0])) == pytest.approx(90)
    pts = torch.tensor([[1.0, 2.0], [6.0, 0.0]])
    assert np.allclose(warp_points(torch.from_numpy(R90)[None].float(), pts[None])[0],
                       rot90_points(pts, 1, w, h))
    rng = np.random.default_rng(0)
    for angle in (10.0, 100.0, 200.0, 350.0):  # random_homography turns clockwise as displayed
        H = random_homography(rng, np.array([50.0, 40.0]), 64, 0.8, angle, shear=0.05)
        assert local_rotation_deg(H, np.array([50.0, 40.0])) == pytest.approx((-angle) % 360, abs=3)
    assert [turn_step(a, 8) for a in (0, 22, 23, 90, 337, 338)] == [0, 0, 1, 2, 7, 0]
    assert [turn_step(a, 4) for a in (44, 46, 181, 316)] == [0, 1, 2, 0]


def test_steered_targets_are_the_teacher_steered_to_the_view(store):
    """With a steerer, each view's target descriptors are S_k of the stored ones, k the view's
    step; the turns come last in the sample, and without a steerer they are 0 and nothing moves."""
    from drkf_sfm.steerers import Steerer
    from drkf_sfm.train.distill_data import local_rotation_deg, turn_step

    images, store = store
    rng = np.random.default_rng(3)
    mats = [np.eye(128, dtype=np.float32)]
    for _ in range(3):
        q, _ = np.linalg.qr(rng.normal(size=(128, 128)))
        mats.append(q.astype(np.float32))
    steerer = Steerer(np.stack(mats), "fake")
    plain = DistillPairs(images, store, crop=96, seed=2, max_targets=400)
    steered = DistillPairs(images, store, crop=96, seed=2, max_targets=400, steerer=steerer)
    turns = set()
    for i in range(8):
        a, b = plain[i], steered[i]
        assert len(a) == len(b) == 15 and int(a[13]) == int(a[14]) == 0
        _, _, H0, H1 = plain.geometry(i)
        for H, v, turn, d_plain, d_steer in ((H0, a[7], b[13], a[6], b[6]), (H1, a[11], b[14], a[10], b[10])):
            c = np.linalg.inv(H) @ [47.5, 47.5, 1]
            assert int(turn) == turn_step(local_rotation_deg(H, c[:2] / c[2]), 4)
            want = torch.nn.functional.normalize(d_plain[v] @ torch.from_numpy(mats[int(turn)]).T, dim=1)
            torch.testing.assert_close(d_steer[v], want, atol=1e-4, rtol=0)
            turns.add(int(turn))
        torch.testing.assert_close(a[0], b[0])  # same views
    assert len(turns) >= 3


def test_steered_descriptor_loss_is_the_plain_one_at_identity():
    from drkf_sfm.train.losses import descriptor_loss

    desc = torch.nn.functional.normalize(torch.randn(2, 128, 8, 8), dim=1)
    out = {"descriptors": desc, "scores": torch.ones(2, 1, 64, 64)}  # a distinct descriptor per cell
    H = torch.eye(3)[None].expand(2, 3, 3)
    m = torch.ones(2, 1, 64, 64, dtype=torch.bool)
    plain = descriptor_loss(out, out, H, m, m)
    eye = torch.eye(128)[None].expand(2, 128, 128)
    assert descriptor_loss(out, out, H, m, m, steer=eye).item() == pytest.approx(plain.item(), rel=1e-5)
    flip = -eye  # a steerer that negates: the true match becomes the worst one
    assert descriptor_loss(out, out, H, m, m, steer=flip).item() > plain.item() + 1


def test_separable_max_pool_is_exact():
    from drkf_sfm.models.keypoints import max_pool_stride1

    ties = (torch.rand(2, 1, 37, 41) > 0.7).float()  # a mask, as ALIKED's NMS pools: mostly ties
    for x in (torch.rand(2, 1, 37, 41) - 0.5, ties):
        for k, p in ((3, 1), (5, 2), (8, 4)):
            ref = torch.nn.functional.max_pool2d(x, k, 1, p)
            assert torch.equal(max_pool_stride1(x, k, p), ref)  # shifted views (no gradient)
            g = x.clone().requires_grad_()
            assert torch.equal(max_pool_stride1(g, k, p), ref)  # the pooling operator (training)


def test_upright_peer_teacher_describes_with_the_peer_itself():
    """turns=1: the peer's own score map; its descriptors are the peer's at those points.
    turns=4 (MOFA): the score map is the mean of the four turned-back maps."""
    from drkf_sfm.models.aliked import load_aliked
    from drkf_sfm.train.teacher import PeerTeacher

    gray = (np.random.default_rng(0).random((64, 96)) * 255).astype(np.uint8)
    up = PeerTeacher(turns=1).targets(gray, max_keypoints=50)
    net = load_aliked()
    img = torch.from_numpy(gray).float().div(255)[None, None].expand(1, 3, 64, 96)
    with torch.no_grad():
        fm, sm = net.dense(img)
        want = net.describe(fm[0], torch.from_numpy(up["keypoints"]))
    np.testing.assert_allclose(up["scores"], sm[0, 0].numpy(), atol=1e-3)
    np.testing.assert_allclose(up["descriptors"], want.numpy(), atol=2e-3)
    mofa = PeerTeacher(turns=4).targets(gray, max_keypoints=50)
    with torch.no_grad():
        mean = sum(torch.rot90(net.dense(torch.rot90(img, k, dims=(-2, -1)).contiguous())[1], -k, dims=(-2, -1))
                   for k in range(4)) / 4
    np.testing.assert_allclose(mofa["scores"], mean[0, 0].numpy(), atol=1e-3)
    with pytest.raises(ValueError, match="quarter turns"):
        PeerTeacher(turns=3)


def test_invariant_targets_are_the_steerers_group_average(store):
    """``invariant=True``: every view's target is normalise(mean_k S_k d), whatever its
    rotation, so both views of a point get the same target and no view is steered (turns 0);
    the group average is unchanged by any power of an exact steerer."""
    from drkf_sfm.steerers import Steerer

    images, store = store
    perm = np.roll(np.eye(128, dtype=np.float32), 32, 0)
    mats = np.stack([np.linalg.matrix_power(perm, k) for k in range(4)])
    steerer = Steerer(mats, "fake")
    plain = DistillPairs(images, store, crop=96, seed=2, max_targets=400)
    inv = DistillPairs(images, store, crop=96, seed=2, max_targets=400, steerer=steerer, invariant=True)
    for i in range(6):
        a, b = plain[i], inv[i]
        assert int(b[13]) == int(b[14]) == 0
        for v, d_plain, d_inv in ((a[7], a[6], b[6]), (a[11], a[10], b[10])):
            want = torch.nn.functional.normalize(sum(d_plain[v] @ torch.from_numpy(m).T for m in mats), dim=1)
            torch.testing.assert_close(d_inv[v], want, atol=1e-4, rtol=0)
            torch.testing.assert_close(d_inv[v] @ torch.from_numpy(perm).T, d_inv[v], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="steerer"):
        DistillPairs(images, store, crop=96, invariant=True)


@pytest.mark.parametrize("invariant", [False, True])
def test_steered_student_stage_trains(store, tmp_path, invariant):
    """A peer stage with a steerer trains (steerable, or invariant to its group average), and
    validation matches over the steerer's powers."""
    from drkf_sfm.steerers import Steerer
    from drkf_sfm.train.validate import keypoint_mma

    images, store = store
    mats = np.stack([np.linalg.matrix_power(np.roll(np.eye(128, dtype=np.float32), 32, 0), k) for k in range(4)])
    path = Steerer(mats, "fake").save(tmp_path / "perm.npz")
    cfg = TrainConfig(stage="drkf-peer", output=str(tmp_path / "run"), iterations=4, batch_size=2,
                      crop=64, threads=1, teacher_targets=str(store.root), desc_head="point",
                      teacher_steerer=str(path), teacher_invariant=invariant)
    tr = Trainer(cfg, images=images)
    assert tr.data.invariant == invariant
    for _ in range(4):
        terms = tr.step()
    assert np.isfinite(terms["total"]) and terms["dis_desc"] > 0
    model = tr.model.eval()
    plain = keypoint_mma(model, images, n_pairs=2, crop=96, max_keypoints=64)
    steered = keypoint_mma(model, images, n_pairs=2, crop=96, max_keypoints=64,
                           steerer=Steerer(mats, "fake"))
    assert 0 <= plain <= 1 and 0 <= steered <= 1


def test_on_checkpoint_gets_the_deployed_model_and_resume_continues(store, tmp_path):
    """The recipes' hook sees the folded (plain-conv) model at every checkpoint; the run's
    final model.pt is the same network."""
    from drkf_sfm.models import RKFConv2d, load_model
    from drkf_sfm.train.loop import train

    images, store = store
    seen = []
    cfg = TrainConfig(stage="drkf-peer", output=str(tmp_path / "run"), iterations=4, batch_size=1,
                      crop=64, threads=1, teacher_targets=str(store.root), desc_head="point",
                      checkpoint_every=2)
    path = train(cfg, images=images, progress=False,
                 on_checkpoint=lambda m, step: seen.append((step, m)))
    assert [s for s, _ in seen] == [2, 4]
    last = seen[-1][1]
    assert last.cfg.variant == "base" and not any(isinstance(m, RKFConv2d) for m in last.modules())
    assert last.meta["step"] == 4
    shipped = load_model(str(path))
    x = torch.rand(1, 1, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(shipped.dense(x)["scores"], last.dense(x)["scores"])

def test_teacher_points_distil_the_strongest_descriptors_and_keep_the_detector_target(store, tmp_path):
    """teacher_points=P: only the P strongest teacher keypoints of a view (a prefix of its slots)
    enter the descriptor distillation; every other term is the same batch's, and P at least the
    slots gives exactly the full loss."""
    images, store = store
    kw = dict(stage="drkf-peer", output=str(tmp_path / "run"), iterations=2, batch_size=2, crop=64,
              threads=1, teacher_targets=str(store.root), desc_head="point", w_loc=1.0)
    full = Trainer(TrainConfig(**kw), images=images)
    items = list(batch(full.data, 0, 2))
    slots = items[5].shape[1]
    assert items[7].sum(1).min() > 2  # a batch whose views hold more than two teacher keypoints
    terms = {}
    for p in (0, slots, 2):
        tr = Trainer(TrainConfig(**kw, teacher_points=p), images=images)
        tr.model.load_state_dict(full.model.state_dict())
        tr.model.eval()
        with torch.no_grad():
            terms[p] = {k: v.item() for k, v in tr._peer_losses(*items).items()}
    assert terms[slots] == terms[0]
    assert terms[2]["dis_desc"] != pytest.approx(terms[0]["dis_desc"], rel=1e-4)
    for k in ("desc", "rep", "det", "loc", "dis_score"):
        assert terms[2][k] == terms[0][k]
    # the two strongest alone, by hand
    from drkf_sfm.train.losses import teacher_descriptor_loss
    with torch.no_grad():
        out0, out1 = tr.model.dense(items[0]), tr.model.dense(items[1], grid=False)
        by_hand = 0.5 * (teacher_descriptor_loss(out0, items[5][:, :2], items[6][:, :2], items[7][:, :2])
                         + teacher_descriptor_loss(out1, items[9][:, :2], items[10][:, :2], items[11][:, :2]))
    assert terms[2]["dis_desc"] == pytest.approx(tr.cfg.lambda2 * by_hand.item(), rel=1e-5)
