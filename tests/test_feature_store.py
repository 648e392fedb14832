"""bench/feature_store.py: keys, the on-disk layout both benchmarks wrote, memory and timings."""

from __future__ import annotations

import hashlib

import numpy as np

from drkf_sfm.bench import feature_store as fs


def _extractor(calls: list):
    def extract(img):
        calls.append(img.shape)
        n = int(img.mean()) % 5 + 1
        return {"keypoints": np.arange(2 * n).reshape(n, 2), "descriptors": np.ones((n, 3)),
                "scores": np.ones(n)}
    return extract


def test_keys_are_those_the_benchmarks_used(tmp_path):
    img = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert fs.content_key(img) == hashlib.sha1(img.tobytes()).hexdigest()[:16] + "-4x3"
    assert fs.content_key(img.T.copy().T) == fs.content_key(img)  # layout, not strides
    (tmp_path / "a b.png").write_bytes(b"picture")
    assert fs.file_key("a b.png", tmp_path / "a b.png") == \
        "a_b.png-" + hashlib.sha1(b"picture").hexdigest()[:12]
    assert fs.safe_name("drkf x1.5-n4096/é+") == "drkf_x1.5-n4096_é_"


def test_store_folder_reads_the_homography_naming(tmp_path):
    fp = "peer  1.0+cpu"  # a run of two disallowed characters: the two namings differ
    assert fs.store_folder(tmp_path, fp) == tmp_path / "peer__1.0_cpu"
    (tmp_path / "peer_1.0_cpu").mkdir()  # written by the homography benchmark before
    assert fs.store_folder(tmp_path, fp) == tmp_path / "peer_1.0_cpu"
    (tmp_path / "peer__1.0_cpu").mkdir()
    assert fs.store_folder(tmp_path, fp) == tmp_path / "peer__1.0_cpu"
    assert fs.store_folder(tmp_path, "sift-n4096-cv4.14.0") == tmp_path / "sift-n4096-cv4.14.0"


def test_files_of_both_earlier_layouts_are_read_not_recomputed(tmp_path):
    kp, desc = np.zeros((2, 2), np.float32), np.ones((2, 4), np.float32)
    # bev-eval wrote keypoints and descriptors; the homography benchmark added seconds
    np.savez(tmp_path / "bev-key.npz", keypoints=kp, descriptors=desc)
    np.savez(tmp_path / "hom-key.npz", seconds=0.25, keypoints=kp, descriptors=desc)
    calls = []
    store = fs.FeatureStore(_extractor(calls), tmp_path)
    never = lambda: (_ for _ in ()).throw(AssertionError("loaded"))  # noqa: E731
    for name in ("bev", "hom"):
        f = store.get(name, never, key=f"{name}-key")
        np.testing.assert_array_equal(f["keypoints"], kp)
        np.testing.assert_array_equal(f["descriptors"], desc)
    assert calls == [] and store.times == [0.25] and store.measured == []


def test_computed_once_saved_atomically_and_found_by_content(tmp_path):
    calls = []
    img = np.full((6, 8), 7, np.uint8)
    a = fs.FeatureStore(_extractor(calls), tmp_path / "fp")
    f = a.get("view", lambda: img)
    assert f["keypoints"].dtype == np.float32 and f["descriptors"].shape == (3, 3)
    assert set(f) == {"keypoints", "descriptors"}
    (path,) = (tmp_path / "fp").iterdir()
    assert path.name == fs.content_key(img) + ".npz"
    feats, seconds = fs.read_features(path)
    assert seconds == a.measured[0] == a.times[0]
    # another run (new store, other in-run name) reads the file, with the recorded time
    b = fs.FeatureStore(_extractor(calls), tmp_path / "fp")
    b.get("other-name", lambda: img.copy())
    assert len(calls) == 1 and b.measured == [] and b.times == [seconds]
    assert not list((tmp_path / "fp").glob("*.tmp*"))


def test_memory_bound_remember_and_no_folder(tmp_path):
    calls = []
    store = fs.FeatureStore(_extractor(calls), None, keep=2)
    imgs = {n: np.full((4, 4), v, np.uint8) for n, v in (("a", 1), ("b", 2), ("c", 3))}
    for n in ("a", "b", "a", "c", "a"):  # c drops a (the oldest), so a is extracted again
        store.get(n, lambda n=n: imgs[n])
    assert len(calls) == 4 and list(store.memory) == ["c", "a"]
    store.get("d", lambda: imgs["a"], remember=False)
    assert "d" not in store.memory and len(calls) == 5
    assert not any(tmp_path.iterdir())  # no folder: nothing on disk


def test_empty_output_keeps_the_descriptor_width():
    out = fs.as_features({"keypoints": np.zeros((0, 2)), "descriptors": np.zeros((0, 128))})
    assert out["keypoints"].shape == (0, 2) and out["descriptors"].shape == (0, 128)


def test_threads_extract_each_picture_once_and_respect_thread_safety(tmp_path):
    """Several threads asking for the same pictures: each is extracted once, and an extractor
    that is not thread-safe never runs in two threads at once."""
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor

    running, overlap, calls = [0], [0], []
    lock = threading.Lock()

    def slow(image):
        with lock:
            running[0] += 1
            overlap[0] = max(overlap[0], running[0])
            calls.append(int(image[0, 0]))
        time.sleep(0.02)
        with lock:
            running[0] -= 1
        return {"keypoints": np.zeros((1, 2)), "descriptors": np.full((1, 2), image[0, 0])}

    imgs = {f"p{v}": np.full((4, 4), v, np.uint8) for v in range(6)}
    store = fs.FeatureStore(slow, tmp_path / "fp", keep=3)
    names = [f"p{v % 6}" for v in range(60)]
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda n: store.get(n, lambda: imgs[n], key=n), names))
    assert sorted(calls) == list(range(6)) and overlap[0] == 1
    assert [int(f["descriptors"][0, 0]) for f in got] == [int(n[1:]) for n in names]

    slow.thread_safe = True  # now it may run in parallel
    running[0], overlap[0], calls[:] = 0, 0, []
    store = fs.FeatureStore(slow, None)
    with ThreadPoolExecutor(4) as pool:
        list(pool.map(lambda n: store.get(n, lambda: imgs[n]), names))
    assert sorted(calls) == list(range(6)) and overlap[0] > 1
