"""Homography benchmark: MMA metric, generated-view ground truth, rotated variants, HPatches loader, CLI."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from drkf_sfm.bench import homography as hg
from drkf_sfm.bench.evaluate import evaluate, match_pair
from drkf_sfm.bench.metrics import MMAAccumulator, PairResult, match_errors, pair_accuracy, project
from drkf_sfm.bench.tables import homography_table


def _matcher():
    """The project's matcher (the same one every benchmark uses)."""
    from drkf_sfm.matching.match import mutual_nn
    return mutual_nn


def _blobs(w: int = 400, h: int = 300, n: int = 60, seed: int = 0, radius: int = 4) -> np.ndarray:
    """Bright discs on black, well separated: their centroids are exact, sub-pixel keypoints."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.uint8)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform([15, 15], [w - 15, h - 15])
        if all(np.linalg.norm(p - q) > 25 for q in pts):
            pts.append(p)
            # draw with sub-pixel centres (shift=4 -> 1/16 px)
            cv2.circle(img, tuple(int(round(v * 16)) for v in p), radius * 16, 255, -1, cv2.LINE_AA, 4)
    return img


def _centroids(img: np.ndarray) -> np.ndarray:
    _, bw = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    n, _, stats, _ = cv2.connectedComponentsWithStats(bw)
    out = []
    for i in range(1, n):
        x, y, ww, hh, area = stats[i]
        if area < 6:
            continue
        patch = img[y:y + hh, x:x + ww].astype(np.float64)
        patch = np.clip(patch - np.median(img), 0, None)  # intensity-weighted, background removed
        ys, xs = np.mgrid[y:y + hh, x:x + ww]
        out.append([(xs * patch).sum() / patch.sum(), (ys * patch).sum() / patch.sum()])
    return np.array(out).reshape(-1, 2)


def _gt_agreement(src: np.ndarray, dst: np.ndarray, H: np.ndarray, margin: float = 10) -> tuple[int, float]:
    """(number of checked blobs, max distance) between H-projected source centroids and the
    nearest centroid detected in the target."""
    c0, c1 = _centroids(src), _centroids(dst)
    proj = project(H, c0)
    h, w = dst.shape
    inside = (proj[:, 0] > margin) & (proj[:, 1] > margin) & (proj[:, 0] < w - margin) & (proj[:, 1] < h - margin)
    proj = proj[inside]
    if len(proj) == 0 or len(c1) == 0:
        return 0, np.inf
    d = np.linalg.norm(proj[:, None] - c1[None], axis=2).min(1)
    return len(proj), float(d.max())


# ---------------------------------------------------------------------------- metrics

def test_identical_features_identity_h_give_mma_one():
    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 500, (300, 2)).astype(np.float32)
    desc = rng.normal(size=(300, 64)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    f = {"keypoints": kp, "descriptors": desc}
    m0, _ = match_pair(f, f, _matcher())
    assert (m0 == np.arange(300)).all()
    acc = pair_accuracy(match_errors(kp, kp, m0, np.eye(3)))
    assert acc[0] == pytest.approx(1.0)


def test_shuffled_descriptors_give_near_zero():
    rng = np.random.default_rng(1)
    kp = rng.uniform(0, 1000, (500, 2)).astype(np.float32)
    desc = rng.normal(size=(500, 128)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    perm = rng.permutation(500)
    m0, _ = match_pair({"keypoints": kp, "descriptors": desc},
                    {"keypoints": kp, "descriptors": desc[perm]}, _matcher())
    assert (m0 >= 0).sum() > 450  # the descriptors still match, to the wrong places
    acc = pair_accuracy(match_errors(kp, kp, m0, np.eye(3)))
    assert acc[-1] < 0.03


def test_known_fraction_of_corrupted_matches():
    rng = np.random.default_rng(2)
    H = np.array([[0.9, 0.1, 20], [-0.05, 1.1, -7], [1e-4, -2e-4, 1]])
    kp0 = rng.uniform(0, 600, (200, 2))
    kp1 = project(H, kp0)
    m0 = np.arange(200)
    bad = rng.choice(200, 60, replace=False)
    kp1[bad] += rng.normal(size=(60, 2)) / np.sqrt(2) * 0 + np.array([30.0, -25.0])  # far off
    kp1[~np.isin(np.arange(200), bad)] += rng.uniform(-0.3, 0.3, (140, 2))  # sub-pixel noise
    acc = pair_accuracy(match_errors(kp0, kp1, m0, H))
    np.testing.assert_allclose(acc, 0.7)
    # MMA averages pairs (not matches); a pair with no match counts as 0
    m_none = np.full(200, -1)
    acc_none = pair_accuracy(match_errors(kp0, kp1, m_none, H))
    assert (acc_none == 0).all()
    total = MMAAccumulator()
    total.add(PairResult("s", "2", "all", acc, (200, 200), 200))
    total.add(PairResult("s", "3", "all", acc_none, (200, 200), 0))
    assert total.summary()["mma"]["5"] == pytest.approx(0.35)


def test_project_behind_camera_is_never_correct():
    H = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 1.0]])
    out = project(H, np.array([[2.0, 0.0], [0.5, 0.0]]))
    assert np.isinf(out[0]).all() and np.isfinite(out[1]).all()


# ---------------------------------------------------------------------------- generated views

@pytest.mark.parametrize("split", hg.SPLITS)
def test_generated_view_ground_truth_matches_content(split):
    src = _blobs()
    cfg = hg.AerialConfig(work_size=400)
    for k in range(4):
        img, H, params = hg.make_view(src, hg.item_rng(5, split, k), split, cfg)
        assert img.dtype == np.uint8 and img.shape == (params["canvas"][1], params["canvas"][0])
        if split == "standard":
            assert abs(params["angle_deg"]) <= 15
        n, dmax = _gt_agreement(src, img, H)
        assert n >= 15, f"view {k}: only {n} blobs inside the canvas"
        assert dmax < 1.0, f"view {k} ({split}, angle {params['angle_deg']:.1f}): GT off by {dmax:.2f} px"


def test_generated_view_not_badly_cropped():
    src = _blobs()
    cfg = hg.AerialConfig(work_size=400)
    for k in range(6):
        img, H, params = hg.make_view(src, hg.item_rng(0, "rotated", k), "rotated", cfg)
        corners = project(H, np.array([[-0.5, -0.5], [399.5, -0.5], [399.5, 299.5], [-0.5, 299.5]]))
        h, w = img.shape
        # the warped photo's bounding box is centred on the canvas ...
        centre = (corners.min(0) + corners.max(0)) / 2
        assert abs(centre[0] - (w - 1) / 2) < 0.01 and abs(centre[1] - (h - 1) / 2) < 0.01
        # ... and holds it entirely unless the canvas hit its cap (1.5 x the long side)
        span = corners.max(0) - corners.min(0)
        for axis, side in ((0, w), (1, h)):
            if side < 600:
                assert span[axis] <= side + 1e-6


def test_rotation_on_expanded_canvas_keeps_everything():
    src = _blobs(200, 120, n=12, seed=3)
    for angle in (0.0, 37.0, 90.0, 180.0, 271.5):
        rot, R = hg.rotate_image(src, angle)
        if angle in (90.0,):
            assert rot.shape == (200, 120)
        n, dmax = _gt_agreement(src, rot, R, margin=0)
        assert n == len(_centroids(src)), "a blob fell off the expanded canvas"
        assert dmax < 0.6
    # counter-clockwise as displayed: the right edge's centre goes to the top
    R, (w, h) = hg.rotation_on_canvas(200, 120, 90.0)
    top = project(R, np.array([[199.0, 59.5]]))[0]
    assert top[1] == pytest.approx(0.0, abs=1e-6) and top[0] == pytest.approx((w - 1) / 2)


def _texture(w: int = 320, h: int = 240, seed: int = 0) -> np.ndarray:
    """Multi-scale smoothed noise: distinctive everywhere, unlike identical blobs."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((h, w), np.float32)
    for cell, amp in ((32, 1.0), (8, 0.6), (3, 0.4)):
        small = rng.uniform(-1, 1, (h // cell + 2, w // cell + 2)).astype(np.float32)
        acc += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    acc = (acc - acc.min()) / (acc.max() - acc.min())
    return (acc * 255).astype(np.uint8)


def _aerial_sources(tmp_path, n=2, textured=False):
    d = tmp_path / "src"
    d.mkdir()
    for i in range(n):
        img = _texture(seed=10 + i) if textured else cv2.GaussianBlur(_blobs(320, 240, n=40, seed=10 + i), (0, 0), 1.0)
        cv2.imwrite(str(d / f"img{i}.png"), img)
    return d


def test_aerial_generation_cached_and_deterministic(tmp_path):
    src = _aerial_sources(tmp_path)
    cfg = hg.AerialConfig(work_size=240)
    seqs, man = hg.build_aerial(src, tmp_path / "c1", "rotated", seed=0, cfg=cfg)
    assert len(seqs) == 2 and all(s.n_pairs == 5 for s in seqs)
    assert seqs[0].reference.load().shape == (180, 240)
    # regenerated from scratch elsewhere: identical views and manifest
    seqs2, man2 = hg.build_aerial(src, tmp_path / "c2", "rotated", seed=0, cfg=cfg)
    assert man["images"] == man2["images"]
    for a, b in zip(seqs, seqs2):
        assert all((a.target(k)[0] == b.target(k)[0]).all() for k in range(5))
    # a second run reuses the cache (files untouched)
    f = next((tmp_path / "c1").rglob("4.png"))
    mtime = f.stat().st_mtime_ns
    hg.build_aerial(src, tmp_path / "c1", "rotated", seed=0, cfg=cfg)
    assert f.stat().st_mtime_ns == mtime
    # another seed, other views; the first image's views do not depend on --max-images
    _, man3 = hg.build_aerial(src, tmp_path / "c1", "rotated", seed=1, cfg=cfg)
    assert man3["images"]["img0"]["views"][0]["angle_deg"] != man["images"]["img0"]["views"][0]["angle_deg"]
    _, man4 = hg.build_aerial(src, tmp_path / "c3", "rotated", seed=0, max_images=1, cfg=cfg)
    assert man4["images"]["img0"] == man["images"]["img0"]
    # GT of the stored views agrees with their content
    ref = seqs[0].reference.load()
    for k in range(5):
        img, H = seqs[0].target(k)
        n, dmax = _gt_agreement(ref, img, H)
        assert n >= 8 and dmax < 1.0


def test_resolve_aerial_dir_default_and_missing(tmp_path):
    with pytest.raises(hg.UserError):
        hg.resolve_aerial_dir(tmp_path / "nope")
    assert hg.resolve_aerial_dir(str(tmp_path)) == tmp_path.resolve()


# ---------------------------------------------------------------------------- HPatches

def _fake_hpatches(tmp_path):
    root = tmp_path / "hpatches-sequences-release"
    ref = _blobs(240, 180, n=25, seed=7)
    for name in ("i_fake", "v_talent", "v_fake"):  # v_talent is one of the 8 D2-Net exclusions
        d = root / name
        d.mkdir(parents=True)
        cv2.imwrite(str(d / "1.ppm"), cv2.cvtColor(ref, cv2.COLOR_GRAY2BGR))  # .ppm is colour
        for k in range(2, 7):
            H = np.array([[1 + 0.02 * k, 0.01 * k, 3.0 * k], [-0.01 * k, 1 - 0.01 * k, 2.0], [1e-5 * k, 0, 1]])
            tgt = cv2.warpPerspective(ref, H, (240 + 10 * k, 180))
            cv2.imwrite(str(d / f"{k}.ppm"), cv2.cvtColor(tgt, cv2.COLOR_GRAY2BGR))
            np.savetxt(d / f"H_1_{k}", H)
    return root


def test_hpatches_loader_and_rotated_variant(tmp_path):
    root = _fake_hpatches(tmp_path)
    seqs = hg.load_hpatches(root)
    assert [s.name for s in seqs] == ["i_fake", "v_fake"] and [s.group for s in seqs] == ["i", "v"]
    assert "v_talent" in hg.HPATCHES_EXCLUDED and len(hg.HPATCHES_EXCLUDED) == 8
    rot, manifest = hg.rotate_sequences(seqs, seed=0)
    rot_again, manifest_again = hg.rotate_sequences(hg.load_hpatches(root), seed=0)
    _, manifest_other = hg.rotate_sequences(seqs, seed=1)
    assert manifest == manifest_again and manifest != manifest_other
    angles = manifest["angles_deg"]["i_fake"]
    assert len(angles) == 5 and all(0 <= a < 360 for a in angles.values())
    ref = rot[0].reference.load()
    for k in range(5):
        img, H = rot[0].target(k)
        orig = seqs[0].targets[k].load()
        R, size = hg.rotation_on_canvas(orig.shape[1], orig.shape[0], angles[str(k + 2)])
        assert img.shape == (size[1], size[0])
        np.testing.assert_allclose(H, R @ seqs[0].homographies[k])
        n, dmax = _gt_agreement(ref, img, H)
        assert n >= 10 and dmax < 1.0
    # the spec loader writes the same thing
    seqs_spec, man_spec = hg.load_split(f"hpatches:{root}", "rotated", tmp_path / "cache", seed=0)
    assert man_spec["angles_deg"] == manifest["angles_deg"]


# ---------------------------------------------------------------------------- end to end

def test_evaluate_hpatches_groups_and_manifest(tmp_path):
    root = _fake_hpatches(tmp_path)
    res = evaluate(f"hpatches:{root}", "both", [("sift", _sift)], tmp_path / "o", matcher=_matcher(),
                   progress=False)
    for split in hg.SPLITS:
        e = res["splits"][split]["methods"]["sift"]
        assert res["splits"][split]["n_pairs"] == 10 and set(e["groups"]) == {"i", "v"}
        assert e["groups"]["i"]["n_pairs"] == 5
    man = json.loads((tmp_path / "o" / "rotated_manifest.json").read_text())
    assert set(man["angles_deg"]) == {"i_fake", "v_fake"}
    assert (tmp_path / "o" / "mma.png").exists()


def _sift(img: np.ndarray) -> dict:
    sift = cv2.SIFT_create(nfeatures=1000)
    kps, desc = sift.detectAndCompute(img, None)
    if desc is None:
        return {"keypoints": np.zeros((0, 2), np.float32), "descriptors": np.zeros((0, 128), np.float32)}
    desc = desc / np.linalg.norm(desc, axis=1, keepdims=True).clip(1e-6)
    return {"keypoints": np.array([k.pt for k in kps], np.float32), "descriptors": desc.astype(np.float32)}


def _base_model_extractor(max_keypoints: int = 512):
    from drkf_sfm.models import build_model
    torch.manual_seed(0)
    model = build_model("base")  # random weights: plumbing only

    def extract(img: np.ndarray) -> dict:
        t = torch.from_numpy(img).float()[None, None] / 255.0
        out = model.extract(t, max_keypoints=max_keypoints)
        return {k: v.numpy() for k, v in out.items()}
    return extract


def test_evaluate_with_callables(tmp_path):
    src = _aerial_sources(tmp_path, n=1, textured=True)
    out = tmp_path / "res"
    res = evaluate(f"aerial:{src}", "both", [("sift", _sift), ("base-random", _base_model_extractor(256))],
                   out, work_size=240, matcher=_matcher(), progress=False)
    saved = json.loads((out / "results.json").read_text())
    assert saved == json.loads(json.dumps(res))
    assert (out / "mma.png").stat().st_size > 1000
    for split in hg.SPLITS:
        info = saved["splits"][split]
        assert info["n_pairs"] == 5 and set(info["methods"]) == {"sift", "base-random"}
        sift = info["methods"]["sift"]
        assert list(sift["mma"]) == [str(t) for t in range(1, 11)]
        assert sift["mma"]["3"] > 0.5  # SIFT on blobs under a homography: most matches right
        assert sift["mean_keypoints"] > 10 and sift["time_per_image_s"] is not None
    assert "rotated MMA@1/3/5/10" in homography_table(saved)


def test_features_cached_on_disk_by_fingerprint(tmp_path):
    """A second run (other output, same cache) extracts nothing and gives the same results."""
    src = _aerial_sources(tmp_path, n=1, textured=True)
    calls = []

    class Counting:
        fingerprint = "sift-test"

        def __call__(self, img):
            calls.append(img.shape)
            return _sift(img)

    kw = dict(work_size=240, matcher=_matcher(), progress=False, plot=False,
              cache_dir=tmp_path / "cache")
    first = evaluate(f"aerial:{src}", "both", [("sift", Counting())], tmp_path / "a", **kw)
    n = len(calls)
    assert n == 11  # one reference shared by both splits, 5 + 5 targets
    again = evaluate(f"aerial:{src}", "both", [("sift", Counting())], tmp_path / "b", **kw)
    assert len(calls) == n
    for split in hg.SPLITS:
        a, b = (r["splits"][split]["methods"]["sift"] for r in (first, again))
        assert a["mma"] == b["mma"] and a["mean_matches"] == b["mean_matches"]
        assert b["time_per_image_s"] == pytest.approx(a["time_per_image_s"], rel=0.5)
    assert len(list((tmp_path / "cache" / "features" / "sift-test").glob("*.npz"))) == 11


def test_cli_end_to_end(tmp_path, monkeypatch):
    extractors = pytest.importorskip("drkf_sfm.features.extractors")
    pytest.importorskip("drkf_sfm.matching.match")
    from drkf_sfm.cli import main

    from drkf_sfm.models import build_model

    real = extractors.get_extractor

    def get_extractor(name, max_keypoints=4096, device="auto"):
        if name == "base-random":  # random weights: plumbing only
            torch.manual_seed(0)
            return extractors.ModelExtractor(build_model("base"), name, 512, "cpu")
        return real(name, max_keypoints=max_keypoints, device=device)

    monkeypatch.setattr(extractors, "get_extractor", get_extractor)
    src = _aerial_sources(tmp_path, textured=True)
    out = tmp_path / "cli"
    rc = main(["eval-homography", "--dataset", f"aerial:{src}", "--split", "both", "--features",
               "sift,base-random", "--output", str(out), "--max-images", "2", "--work-size", "240",
               "--no-progress"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res["splits"]) == {"standard", "rotated"}
    assert set(res["splits"]["rotated"]["methods"]) == {"sift", "base-random"}
    assert (out / "mma.png").exists()
    assert res["splits"]["standard"]["methods"]["sift"]["mean_keypoints"] > 10


def test_unavailable_method_is_skipped(tmp_path, capsys):
    extractors = pytest.importorskip("drkf_sfm.features.extractors")
    if extractors.available_extractors().get("xfeat"):
        pytest.skip("xfeat is installed here")
    src = _aerial_sources(tmp_path, n=1, textured=True)
    res = evaluate(f"aerial:{src}", "standard", [("sift", _sift), "xfeat"], tmp_path / "o",
                   work_size=160, matcher=_matcher(), progress=False, plot=False)
    assert "xfeat" in res["skipped"] and "skipping xfeat" in capsys.readouterr().out
    assert list(res["splits"]["standard"]["methods"]) == ["sift"]


def test_merge_runs_for_one_figure():
    from drkf_sfm.bench.plots import merge_runs
    from drkf_sfm.errors import UserError

    def run(methods, seed=0, n=5):
        return {"dataset": "aerial", "settings": {"max_keypoints": 4096, "seed": seed, "max_images": None},
                "splits": {"rotated": {"n_pairs": n, "methods": {m: {"mma": {"1": v}} for m, v in methods.items()}}}}

    a, b = run({"x": 0.1, "y": 0.2}), run({"y": 0.3, "z": 0.4})
    merged = merge_runs([a, b], ["a", "b"], ["z", "y"], {"y": "Y"})
    assert merged["splits"]["rotated"]["methods"] == {"z": {"mma": {"1": 0.4}}, "Y": {"mma": {"1": 0.3}}}
    assert a["splits"]["rotated"]["methods"]["y"]["mma"]["1"] == 0.2  # inputs untouched
    assert list(merge_runs([a, b])["splits"]["rotated"]["methods"]) == ["x", "y", "z"]
    with pytest.raises(UserError, match="b differs in settings.seed"):
        merge_runs([a, run({}, seed=1)], ["a", "b"])
    with pytest.raises(UserError, match="b has other pairs in split rotated"):
        merge_runs([a, run({}, n=4)], ["a", "b"])
    with pytest.raises(UserError, match="no results for w"):
        merge_runs([a], methods=["w"])


def test_rotation_of_a_pair_is_counter_clockwise_as_displayed():
    """The rotated split's angle (cv2 / np.rot90 sense) is what rotation_deg reads back."""
    from drkf_sfm.bench.metrics import rotation_deg

    for angle in (0.0, 30.0, 90.0, 200.0, 345.0):
        R, (w, h) = hg.rotation_on_canvas(200, 120, angle)
        assert rotation_deg(R, (99.5, 59.5)) == pytest.approx(angle % 360, abs=1e-6)
    src = np.zeros((120, 200), np.uint8)
    src[10, 190] = 255  # near the top-right corner; np.rot90 (k=1) takes it to the top-left
    rot, R = hg.rotate_image(src, 90.0)
    assert np.array_equal(rot, np.rot90(src))
