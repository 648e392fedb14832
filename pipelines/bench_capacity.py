"""The student's cost at other capacities: drkf-v3's architecture at its width, at 2x channels,
with a point head of 512 hidden units, and without the full-resolution detector branch, on one 1600x1200 photo (untrained weights:
only the cost is measured; what a width gains needs a training run).

    python pipelines/bench_capacity.py [--threads 2] [--repeats 5]

Interleaved rounds after a warm-up; prints the median seconds per photo (network, keypoints
and descriptors, as extraction runs them), the parameters and the ratio to the shipped width.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import torch

from drkf_sfm.models import build_model

PHOTO = Path("../shared/datasets/seneca/images")  # a training survey: only timed, never scored


def variants(config: dict) -> dict[str, dict]:
    wide = [(2 * c, n) for c, n in config["stages"]]
    return {"shipped width": config, "2x channels": {**config, "stages": wide},
            "point head 512 hidden": {**config, "point_hidden": 512},
            "no full-resolution detector branch": {**config, "fine_detector": False}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--weights", default="drkf_sfm/models/weights/drkf-v3.pt")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = dict(torch.load(args.weights, map_location="cpu", weights_only=False)["config"])
    config["stages"] = [tuple(s) for s in config["stages"]]
    photo = sorted(PHOTO.glob("*.[jJ][pP][gG]"))[0]
    gray = cv2.resize(cv2.imread(str(photo), cv2.IMREAD_GRAYSCALE), (1600, 1200), interpolation=cv2.INTER_AREA)
    image = torch.from_numpy(gray).float().div(255)[None, None]
    variant, n_rot = config.pop("variant"), config.pop("n_rot")
    # as extraction runs them: batch norm folded, channels-last (DRKFNet.for_inference)
    models = {name: build_model(variant, n_rot, **cfg).for_inference() for name, cfg in variants(config).items()}
    times: dict[str, list[float]] = {name: [] for name in models}
    with torch.no_grad():
        for m in models.values():
            m.extract(image, 4096)  # warm-up
        for _ in range(args.repeats):
            for name, m in models.items():
                t0 = time.perf_counter()
                m.extract(image, 4096)
                times[name].append(time.perf_counter() - t0)
    ref = statistics.median(times["shipped width"])
    print(f"| student | parameters | s per 1600x1200 photo ({args.threads} threads) | / shipped |")
    print("|---|---|---|---|")
    for name, m in models.items():
        t = statistics.median(times[name])
        params = sum(p.numel() for p in m.parameters())
        print(f"| {name} | {params:,} | {t:.3f} | {t / ref:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
