"""Matching speed: pairs per second of the matcher alone and of the whole ``match`` stage.

    python pipelines/bench_match.py                      # synthetic 4096 x 128 descriptors
    python pipelines/bench_match.py --features OUT/features.h5 --pairs OUT/pairs.txt
    python pipelines/bench_match.py --reference          # also the original mutual NN

The stage figure includes reading features.h5 and writing matches.h5 (one flushed group per
pair). The machine's load average is printed with the figures: on a shared machine it moves
them more than anything else.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from drkf_sfm.features import h5io
from drkf_sfm.features.extractors import resolve_device
from drkf_sfm.matching import confs, match, pairs

REPO = Path(__file__).resolve().parents[1]


def _reference():
    """The original mutual NN, kept by the tests (tests/mutual_nn_reference.py)."""
    spec = importlib.util.spec_from_file_location("ref", REPO / "tests" / "mutual_nn_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.reference_mutual_nn


def _synthetic(path: Path, n_images: int, n_kp: int, dim: int) -> list[str]:
    rng = np.random.default_rng(0)
    base = rng.normal(size=(n_kp, dim)).astype(np.float32)
    names = [f"img{i:03d}.jpg" for i in range(n_images)]
    # named as ALIKED-n16rot's features, so a steered matcher takes its shipped steerer
    conf = {"output": f"feats-synthetic-n{n_kp}", "model": {"name": "aliked-n16rot"}}
    with h5io.open_output(path, "features", json.dumps(conf)) as f:
        for name in names:
            d = base + rng.normal(size=base.shape).astype(np.float32)
            h5io.write_features(f, name, {"keypoints": rng.uniform(0, 1600, (n_kp, 2)),
                                          "scores": np.ones(n_kp),
                                          "descriptors": d / np.linalg.norm(d, axis=1, keepdims=True)},
                                (1600, 1200))
    return names


def _time_pairs(fn, pair_list: list, min_seconds: float, cuda: bool) -> tuple[float, float]:
    """(pairs per second, CPU milliseconds per pair) of ``fn(name0, name1)`` over
    ``pair_list``, repeated to ``min_seconds``. CPU time moves less with the load than wall time."""
    fn(*pair_list[0])
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    sync()
    done, t0, c0 = 0, time.perf_counter(), time.process_time()
    while True:
        for a, b in pair_list:
            fn(a, b)
            done += 1
        sync()
        if time.perf_counter() - t0 >= min_seconds:
            return done / (time.perf_counter() - t0), (time.process_time() - c0) / done * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--features", type=Path, help="a features.h5 (default: synthetic)")
    ap.add_argument("--pairs", type=Path, help="its pairs.txt (default: sequential, overlap 10)")
    ap.add_argument("--images", type=int, default=24, help="synthetic images (default 24)")
    ap.add_argument("--keypoints", type=int, default=4096, help="synthetic keypoints (default 4096)")
    ap.add_argument("--dim", type=int, default=128, help="synthetic descriptor size (default 128)")
    ap.add_argument("--matcher", default="mutual-nn", help="matcher conf (default mutual-nn)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--seconds", type=float, default=10.0, help="minimum time per figure")
    ap.add_argument("--reference", action="store_true", help="also time the original mutual NN")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = resolve_device(args.device)
    tmp = Path(tempfile.mkdtemp(prefix="bench_match_"))
    features = args.features or tmp / "features.h5"
    names = h5io.list_names(features) if args.features else \
        _synthetic(features, args.images, args.keypoints, args.dim)
    pair_list = pairs.read_pairs(args.pairs) if args.pairs else pairs.sequential(names, 10)
    pairs_path = pairs.write_pairs(pair_list, tmp / "pairs.txt")

    conf, matcher = confs.resolve(args.matcher)
    conf, matcher = confs.bind_features(conf, matcher, h5io.read_conf(features))
    with h5io.open_input(features) as f:
        used = sorted({n for p in pair_list for n in p})
        feats = {n: torch.from_numpy(np.ascontiguousarray(h5io.read_features(f, n)["descriptors"].T))
                 .to(dev) for n in used}
    prepared = {n: matcher.prepare({"descriptors": d}) for n, d in feats.items()}
    sizes = sorted({len(d) for d in feats.values()})
    rows = []
    cuda = dev.type == "cuda"
    if args.reference:
        ref = _reference()
        r = matcher.conf if conf["model"]["name"] == "mutual-nn" else {}
        rows.append(("original mutual NN (matcher only)", _time_pairs(
            lambda a, b: ref(feats[a], feats[b], r.get("ratio"), r.get("max_distance")),
            pair_list, args.seconds, cuda)))
    rows.append((f"{conf['output']} (matcher only)", _time_pairs(
        lambda a, b: matcher.match(prepared[a], prepared[b]), pair_list, args.seconds, cuda)))
    out = tmp / "matches.h5"
    t0, c0 = time.perf_counter(), time.process_time()
    match.main(conf, pairs_path, features, out, device=str(dev), overwrite=True)
    stage, cpu = time.perf_counter() - t0, time.process_time() - c0
    rows.append((f"match stage, {len(pair_list)} pairs (features.h5 -> matches.h5)",
                 (len(pair_list) / stage, cpu / len(pair_list) * 1e3)))

    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                         text=True).stdout.strip()
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"\ncommit {rev}; device {dev}; torch {torch.__version__}, {torch.get_num_threads()} "
          f"threads; {os.cpu_count()} cores; load average {load} (1/5/15 min)")
    print(f"keypoints per image: {sizes[0]}" + (f"-{sizes[-1]}" if len(sizes) > 1 else "")
          + f"; descriptor size {next(iter(feats.values())).shape[1]}\n")
    print("| what | pairs/s | CPU ms/pair |\n|---|---:|---:|")
    for what, (rate, cpu) in rows:
        print(f"| {what} | {rate:.1f} | {cpu:.0f} |")
    for p in tmp.iterdir():
        p.unlink()
    tmp.rmdir()
    return 0


if __name__ == "__main__":
    sys.exit(main())
