"""RKF re-parameterization, rotation equivariance, MOFA and keypoint extraction."""

import math
import tempfile
from pathlib import Path

import pytest
import torch

from drkf_sfm.models import MOFA, RKFConv2d, build_model, set_explicit
from drkf_sfm.models.rkf import rotate_kernel

torch.manual_seed(0)
torch.set_num_threads(1)


def rot(x, k=1):
    return torch.rot90(x, k, dims=(-2, -1))


def randomize_bn(model):
    """Non-trivial BatchNorm statistics, so that eval-mode BN is part of what is tested."""
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.1, 0.1)
    return model


@pytest.mark.parametrize("fusion", ["sum", "learned"])
@pytest.mark.parametrize("n_rot", [4, 8])
def test_rkf_layer_fold_matches_branches(fusion, n_rot):
    layer = RKFConv2d(5, 7, 3, n_rot=n_rot, fusion=fusion)
    if fusion == "learned":
        layer.branch_weight.data.uniform_(-1, 1)
    x = torch.randn(2, 5, 19, 23)
    layer.explicit = True
    y_branches = layer(x)
    conv = layer.to_conv()
    assert isinstance(conv, torch.nn.Conv2d)
    torch.testing.assert_close(conv(x), y_branches, atol=1e-5, rtol=1e-5)
    layer.explicit = False
    torch.testing.assert_close(layer(x), y_branches, atol=1e-5, rtol=1e-5)


def test_rkf_folded_forward_has_same_gradients():
    layer = RKFConv2d(3, 4, 3, fusion="learned")
    x = torch.randn(1, 3, 12, 12)
    grads = []
    for explicit in (True, False):
        layer.zero_grad()
        layer.explicit = explicit
        (layer(x) ** 2).sum().backward()
        grads.append((layer.weight.grad.clone(), layer.branch_weight.grad.clone()))
    torch.testing.assert_close(grads[0][0], grads[1][0], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(grads[0][1], grads[1][1], atol=1e-4, rtol=1e-4)


def test_rkf_layer_equivariance_n4():
    layer = RKFConv2d(3, 6, 3, n_rot=4, fusion="sum")
    layer.explicit = True
    x = torch.randn(1, 3, 16, 20)
    for k in range(1, 4):
        torch.testing.assert_close(layer(rot(x, k)), rot(layer(x), k), atol=1e-5, rtol=1e-5)


def test_plain_conv_is_not_equivariant():
    """Guards the equivariance test: it must be able to fail."""
    conv = torch.nn.Conv2d(3, 6, 3, padding=1)
    x = torch.randn(1, 3, 16, 16)
    assert (conv(rot(x)) - rot(conv(x))).abs().max() > 1e-2


def test_rotate_kernel_bilinear_agrees_with_rot90():
    w = torch.randn(4, 2, 3, 3)
    near = rotate_kernel(w, math.pi / 2 + 1e-6)  # takes the resampling path
    torch.testing.assert_close(near, rot(w), atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("fusion", ["sum", "learned"])
@pytest.mark.parametrize("size", [(64, 96), (61, 90)])
def test_network_deploy_is_exact(fusion, size):
    model = randomize_bn(build_model("rkf", fusion=fusion)).eval()
    for m in model.modules():
        if isinstance(m, RKFConv2d) and m.branch_weight is not None:
            m.branch_weight.data.uniform_(-1, 1)
    set_explicit(model, True)
    deployed = model.deploy().eval()
    assert not any(isinstance(m, RKFConv2d) for m in deployed.modules())
    assert set(deployed.state_dict()) == set(build_model("base").state_dict())
    x = torch.rand(1, 1, *size)
    with torch.no_grad():
        a, b = model.dense(x), deployed.dense(x)
    h, w = size
    assert a["descriptors"].shape == (1, 128, math.ceil(h / 8), math.ceil(w / 8))
    assert a["scores"].shape == (1, 1, h, w)
    torch.testing.assert_close(b["descriptors"], a["descriptors"], atol=1e-4, rtol=0)
    torch.testing.assert_close(b["scores"], a["scores"], atol=1e-4, rtol=0)


def test_network_equivariance_rkf_sum():
    model = randomize_bn(build_model("rkf", fusion="sum")).eval()
    x = torch.rand(1, 1, 64, 96)
    with torch.no_grad():
        ref = model.dense(x)["descriptors"]
        for k in range(1, 4):
            out = model.dense(rot(x, k))["descriptors"]
            torch.testing.assert_close(out, rot(ref, k), atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("fusion", ["sum", "learned"])
def test_point_descriptor_head_deploys_exactly(fusion):
    model = randomize_bn(build_model("rkf", fusion=fusion, desc_head="point")).eval()
    deployed = model.deploy().eval()
    assert set(deployed.state_dict()) == set(build_model("base", desc_head="point").state_dict())
    x = torch.rand(1, 1, 61, 90)
    with torch.no_grad():
        a, b = model.dense(x), deployed.dense(x)
    assert a["descriptors"].shape == (1, 128, 8, 12)
    torch.testing.assert_close(b["descriptors"], a["descriptors"], atol=1e-4, rtol=0)
    kp = deployed.extract(x, max_keypoints=50)
    assert kp["descriptors"].shape == (len(kp["keypoints"]), 128)
    torch.testing.assert_close(kp["descriptors"].norm(dim=1), torch.ones(len(kp["keypoints"])))


def test_point_head_describes_the_point_itself():
    """The grid descriptors are the head at the cell centres, the keypoint descriptors the head
    at the keypoints (not an interpolation of the grid), and nearby points differ."""
    from drkf_sfm.models.network import cell_centres

    model = randomize_bn(build_model("base", desc_head="point")).eval()
    x = torch.rand(1, 1, 64, 96)
    with torch.no_grad():
        maps = model.dense(x)
        centres = cell_centres(8, 12)[None]
        torch.testing.assert_close(maps["describe"](centres).reshape(1, 128, 8, 12), maps["descriptors"])
        near = maps["describe"](torch.tensor([[[30.0, 30.0], [32.0, 30.0]]]))
        kp = model.extract(x, max_keypoints=20)
        again = maps["describe"](kp["keypoints"][None])[0].t()
    assert (near[0, :, 0] * near[0, :, 1]).sum() < 0.999
    torch.testing.assert_close(kp["descriptors"], again)


def test_base_network_is_not_equivariant():
    model = randomize_bn(build_model("base")).eval()
    x = torch.rand(1, 1, 64, 96)
    with torch.no_grad():
        d = model.dense(rot(x))["descriptors"] - rot(model.dense(x)["descriptors"])
    assert d.abs().max() > 1e-2


def test_mofa_equivariance_with_base():
    mofa = MOFA(randomize_bn(build_model("base")).eval(), n_rot=4)
    x = torch.rand(1, 1, 64, 96)
    with torch.no_grad():
        ref = mofa.dense(x)
        for k in range(1, 4):
            out = mofa.dense(rot(x, k))
            torch.testing.assert_close(out["descriptors"], rot(ref["descriptors"], k), atol=1e-5, rtol=1e-4)
            torch.testing.assert_close(out["scores"], rot(ref["scores"], k), atol=1e-5, rtol=1e-4)
    # Descriptors stay unit-norm after averaging.
    torch.testing.assert_close(ref["descriptors"].norm(dim=1), torch.ones_like(ref["descriptors"][:, 0]))


def test_mofa_other_n_rot_runs():
    mofa = MOFA(build_model("base").eval(), n_rot=8)
    with torch.no_grad():
        out = mofa.dense(torch.rand(1, 1, 61, 83))
    assert out["descriptors"].shape == (1, 128, 8, 11) and out["scores"].shape == (1, 1, 61, 83)
    assert torch.isfinite(out["descriptors"]).all()


def test_extract_shapes_topk_and_border():
    model = build_model("base").eval()
    x = torch.rand(1, 1, 120, 160)
    out = model.extract(x, max_keypoints=100, border=6)
    kp = out["keypoints"]
    assert kp.shape == (100, 2) and out["scores"].shape == (100,) and out["descriptors"].shape == (100, 128)
    assert (kp[:, 0] >= 5.5).all() and (kp[:, 0] <= 160 - 6 - 0.5).all()
    assert (kp[:, 1] >= 5.5).all() and (kp[:, 1] <= 120 - 6 - 0.5).all()
    assert torch.all(out["scores"][:-1] >= out["scores"][1:])
    torch.testing.assert_close(out["descriptors"].norm(dim=1), torch.ones(100))
    many = model.extract(x, max_keypoints=100000)
    assert 100 < len(many["keypoints"]) < 120 * 160 / 4  # NMS thins the map


def test_extract_rejects_images_smaller_than_a_cell():
    model = build_model("base").eval()
    with pytest.raises(ValueError, match="smaller than one"):
        model.extract(torch.rand(1, 1, 7, 40))
    with pytest.raises(ValueError, match="smaller than one"):
        MOFA(model).extract(torch.rand(1, 1, 40, 5))


def test_fine_detector_option_deploys_exactly():
    model = randomize_bn(build_model("rkf", fine_detector=True)).eval()
    set_explicit(model, True)
    deployed = model.deploy().eval()
    x = torch.rand(1, 1, 40, 56)
    with torch.no_grad():
        torch.testing.assert_close(deployed.dense(x)["scores"], model.dense(x)["scores"], atol=1e-4, rtol=0)


@pytest.mark.parametrize("variant", ["base", "rkf"])
def test_inference_copy_folds_batch_norm_and_computes_the_same(variant):
    """``for_inference`` (what extraction runs): no batch norm left, channels-last weights, and
    the same maps, descriptors and keypoints as the network it came from."""
    model = randomize_bn(build_model(variant, desc_head="point", fine_detector=True)).eval()
    fast = model.for_inference()
    assert fast.cfg.variant == "base" and model.cfg.variant == variant  # the original is untouched
    assert not any(isinstance(m, (torch.nn.BatchNorm2d, RKFConv2d)) for m in fast.modules())
    convs = [m for m in fast.modules() if isinstance(m, torch.nn.Conv2d)]
    assert convs and all(c.weight.is_contiguous(memory_format=torch.channels_last) for c in convs)
    x = torch.rand(1, 1, 61, 90)
    xy = torch.rand(1, 40, 2) * torch.tensor([89.0, 60.0])
    with torch.no_grad():
        a, b = model.dense(x), fast.dense(x)
        torch.testing.assert_close(b["scores"], a["scores"], atol=1e-5, rtol=0)
        torch.testing.assert_close(b["descriptors"], a["descriptors"], atol=1e-5, rtol=0)
        torch.testing.assert_close(b["describe"](xy), a["describe"](xy), atol=1e-5, rtol=0)
    ka, kb = model.extract(x, max_keypoints=50), fast.extract(x, max_keypoints=50)
    torch.testing.assert_close(kb["keypoints"], ka["keypoints"], atol=1e-4, rtol=0)


@pytest.mark.parametrize("name", ["drkf", "base", "drkf-v3-wide"])
def test_shipped_weights_load_and_extract_on_a_real_image(name):
    import cv2

    from conftest import CALITERRA
    from drkf_sfm.models import available_weights, load_model

    assert name in available_weights()
    model = load_model(name)
    assert model.cfg.variant == "base"  # deployed: plain convolutions only
    assert not any(isinstance(m, RKFConv2d) for m in model.modules())
    img = cv2.imread(str(CALITERRA / "IMG_9390.jpg"), cv2.IMREAD_GRAYSCALE)
    img = cv2.resize(img, (640, 480), interpolation=cv2.INTER_AREA)
    x = torch.from_numpy(img).float()[None, None] / 255
    out = model.extract(x, max_keypoints=1024)
    assert out["keypoints"].shape == (1024, 2) and out["descriptors"].shape == (1024, 128)
    assert out["keypoints"][:, 0].std() > 100 and out["keypoints"][:, 1].std() > 80

    # Trained, not random: against the same scene shifted by (21, 13) px (not a multiple of the
    # 8-px cell), most mutual matches are correct; a random-weight network gets almost none.
    # (Measured 0.81, 0.97 with a cell-aligned shift; the v1 weights without the full-resolution
    # detector branch got 0.42: see docs/results.md, "Known limits".)
    def precision(m):
        a = m.extract(x[..., :448, :608], max_keypoints=1024)
        b = m.extract(x[..., 13:461, 21:629], max_keypoints=1024)
        sim = a["descriptors"] @ b["descriptors"].t()
        nn = sim.argmax(1)
        mutual = sim.argmax(0)[nn] == torch.arange(len(nn))
        err = (a["keypoints"][mutual] - torch.tensor([21.0, 13.0]) - b["keypoints"][nn[mutual]]).norm(dim=1)
        return (err < 3).float().mean().item()

    torch.manual_seed(0)
    assert precision(model) > 0.6
    assert precision(build_model("base").eval()) < 0.1


def test_quadratic_refinement_finds_the_peak_of_a_parabola_and_extraction_takes_it():
    from drkf_sfm.models.keypoints import extract_keypoints, refine_quadratic

    h, w = 24, 32
    yy, xx = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    peak = torch.tensor([[12.3, 9.8]])
    scores = (1 - 0.01 * ((xx - peak[0, 0]) ** 2 + 2 * (yy - peak[0, 1]) ** 2)).clamp(min=0)
    refined = refine_quadratic(scores, torch.tensor([[12.0, 10.0]]))
    torch.testing.assert_close(refined, peak, atol=1e-4, rtol=0)
    # a flat neighbourhood (no curvature) stays on its pixel
    torch.testing.assert_close(refine_quadratic(torch.ones(h, w), torch.tensor([[5.0, 6.0]])),
                               torch.tensor([[5.0, 6.0]]))
    dense = torch.randn(1, 8, h // 8, w // 8)
    out = extract_keypoints(scores[None, None], dense, max_keypoints=1, border=2, subpixel="quadratic")
    torch.testing.assert_close(out[0]["keypoints"], peak, atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="subpixel"):
        extract_keypoints(scores[None, None], dense, max_keypoints=1, subpixel="cubic")


@pytest.mark.parametrize("train_mode", [False, True])
def test_widened_network_computes_the_same_and_can_use_its_new_channels(train_mode):
    """widen(): 2x the channels at every scale, the same scores and descriptors (eval-mode BN and
    batch statistics alike); the weights that read the new channels get a gradient at once."""
    from drkf_sfm.models.widen import widen

    narrow = randomize_bn(build_model("base", desc_head="point")).eval()
    wide = widen(narrow, 2)
    assert [c for c, _ in wide.cfg.stages] == [2 * c for c, _ in narrow.cfg.stages]
    assert sum(p.numel() for p in wide.parameters()) > 2 * sum(p.numel() for p in narrow.parameters())
    x, xy = torch.rand(2, 1, 61, 90), torch.rand(2, 40, 2) * torch.tensor([89.0, 60.0])
    narrow.train(train_mode), wide.train(train_mode)
    a, b = narrow.dense(x), wide.dense(x)
    torch.testing.assert_close(b["logits"], a["logits"], atol=1e-5, rtol=0)
    torch.testing.assert_close(b["descriptors"], a["descriptors"], atol=1e-5, rtol=0)
    torch.testing.assert_close(b["describe"](xy), a["describe"](xy), atol=1e-5, rtol=0)
    (b["logits"].square().mean() + b["describe"](xy)[:, :3].sum()).backward()
    c_last = narrow.cfg.stages[-1][0]
    assert wide.detector.weight.grad[:, c_last:].abs().sum() > 0
    c_first = narrow.cfg.stages[0][0]
    assert wide.fine[0].conv.weight.grad[:, c_first:].abs().sum() > 0
    with pytest.raises(ValueError, match="deployed"):
        widen(build_model("rkf"), 2)


def test_widened_point_head_describes_the_same_and_learns_through_its_new_units():
    """widen_point_head(): more hidden units in the point head, the same descriptors; the new
    units' outgoing weights get a gradient at once, and the wider head saves and loads."""
    from drkf_sfm.models import load_model, save_model
    from drkf_sfm.models.widen import widen_point_head

    narrow = randomize_bn(build_model("base", desc_head="point")).eval()
    wide = widen_point_head(narrow, 512)
    assert wide.cfg.point_hidden == 512 and wide.point_head.mlp[0].weight.shape[0] == 512
    x, xy = torch.rand(2, 1, 61, 90), torch.rand(2, 40, 2) * torch.tensor([89.0, 60.0])
    a, b = narrow.dense(x), wide.dense(x)
    torch.testing.assert_close(b["logits"], a["logits"], atol=0, rtol=0)
    torch.testing.assert_close(b["describe"](xy), a["describe"](xy), atol=1e-6, rtol=0)
    b["describe"](xy)[:, :3].sum().backward()
    assert wide.point_head.mlp[2].weight.grad[:, 256:].abs().sum() > 0
    with tempfile.TemporaryDirectory() as d:
        back = load_model(str(save_model(wide, Path(d) / "w.pt", wide.meta)))
    assert back.cfg.point_hidden == 512
    torch.testing.assert_close(back.dense(x)["describe"](xy), b["describe"](xy), atol=0, rtol=0)
    with pytest.raises(ValueError, match=">="):
        widen_point_head(wide, 256)
    with pytest.raises(ValueError, match="point"):
        widen_point_head(build_model("base"), 512)
