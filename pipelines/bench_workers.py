"""Extraction and matching wall time: one item at a time on all of PyTorch's threads (the stages
before ``executor.ThreadExecutor``) against one item per core on one thread each (the default
now), on an idle machine and beside a busy process.

    python pipelines/bench_workers.py --images ../shared/datasets/caliterra/images \
        --extract 16 --pairs OUT/pairs.txt --features OUT/features.h5 --match 300

Each figure is one ``extract.main`` / ``match.main`` call in a fresh sub-process (so PyTorch's
thread pool starts clean), on the first ``--extract`` photos and the first ``--match`` pairs;
"busy" runs them beside ``--busy`` processes spinning on one core each, as another job on the
machine would. Both ways write the same matches byte for byte; extraction may differ in the
last bit of a float (PyTorch's sums depend on its thread count).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

_RUN = r"""
import json, sys, time
from pathlib import Path
import torch
from drkf_sfm import executor
from drkf_sfm.features import extract
from drkf_sfm.matching import match, pairs
stage, mode, args = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
if mode == "serial":  # the stages before ThreadExecutor: one item at a time, torch's threads
    extract.local_executor = match.local_executor = lambda *a: executor.Executor()
threads = torch.get_num_threads()
t0 = time.perf_counter()
if stage == "extract":
    extract.main("drkf", Path(args["images"]), Path(args["out"]), image_list=args["names"],
                 device="cpu", overwrite=True)
else:
    match.main("mutual-nn", Path(args["pairs"]), Path(args["features"]), Path(args["out"]),
               device="cpu", overwrite=True)
print(json.dumps({"wall_s": time.perf_counter() - t0, "torch_threads": threads}))
"""


def _one(stage: str, mode: str, args: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", _RUN, stage, mode, json.dumps(args)],
                         capture_output=True, text=True, cwd=REPO)
    if out.returncode:
        raise SystemExit(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=Path, required=True, help="photos for extraction")
    ap.add_argument("--extract", type=int, default=16, help="photos to extract (0: skip)")
    ap.add_argument("--features", type=Path, help="features.h5 for matching")
    ap.add_argument("--pairs", type=Path, help="its pairs.txt")
    ap.add_argument("--match", type=int, default=300, help="pairs to match (0: skip)")
    ap.add_argument("--busy", type=int, default=1, help="busy processes in the loaded runs")
    a = ap.parse_args(argv)
    from drkf_sfm.features.images import list_images
    from drkf_sfm.matching import pairs

    tmp = Path(tempfile.mkdtemp(prefix="bench_workers_"))
    jobs = []
    if a.extract:
        names = list_images(a.images)[:a.extract]
        jobs.append(("extract", len(names), {"images": str(a.images), "names": names,
                                             "out": str(tmp / "f.h5")}))
    if a.match and a.features and a.pairs:
        p = pairs.write_pairs(pairs.read_pairs(a.pairs)[:a.match], tmp / "p.txt")
        jobs.append(("match", a.match, {"pairs": str(p), "features": str(a.features),
                                        "out": str(tmp / "m.h5")}))
    rows = []
    for load in ("idle", "busy"):
        spin = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                for _ in range(a.busy if load == "busy" else 0)]
        try:
            time.sleep(1.0 if spin else 0.0)
            for stage, n, args in jobs:
                for mode in ("serial", "workers"):
                    r = _one(stage, mode, args)
                    rows.append((stage, n, load, mode, r))
                    print(f"{stage} {n} {load} {mode}: {r['wall_s']:.1f} s", flush=True)
        finally:
            for s in spin:
                s.kill()
                s.wait()
    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                         text=True).stdout.strip()
    print(f"\ncommit {rev}; {os.cpu_count()} cores; busy = beside {a.busy} spinning process(es)\n")
    print("| stage | items | machine | one at a time, torch threads | one per core, 1 thread each "
          "|\n|---|---:|---|---:|---:|")
    for i in range(0, len(rows), 2):
        (stage, n, load, _, serial), (_, _, _, _, par) = rows[i], rows[i + 1]
        print(f"| {stage} | {n} | {load} | {serial['wall_s']:.1f} s ({serial['torch_threads']}) "
              f"| {par['wall_s']:.1f} s |")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
