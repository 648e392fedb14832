"""Extraction time per photo of the shipped features beside SIFT and XFeat, and on a GPU the
extraction and matching throughput.

    python pipelines/bench_extract_speed.py [--features drkf,drkf-v1,sift,xfeat] [--size 1600x1200]
        [--threads 2] [--repeats 5] [--device cpu|cuda] [--profile]

Interleaved rounds (one photo through every extractor per round, after a warm-up) on real
caliterra photos resized to ``--size``; the median seconds per photo is the figure. On
``--device cuda`` it also reports photos/s and the matcher's pairs/s for 4096 keypoints (the
issue's targets: 50 photos/s and 500 pairs/s on one H100). A peer whose package is missing is
skipped with a notice.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import cv2
import torch

from drkf_sfm.features.extractors import ExtractorUnavailable, get_extractor
from drkf_sfm.features.images import list_images, read_image
from drkf_sfm.matching import confs

PHOTOS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "caliterra" / "images"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--features", default="drkf,drkf-v1,sift,xfeat")
    p.add_argument("--size", default="1600x1200")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="cpu")
    p.add_argument("--images", type=Path, default=PHOTOS)
    p.add_argument("--profile", action="store_true",
                   help="after the timing, the operators of one more extraction per feature (torch.profiler)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    w, h = (int(v) for v in args.size.split("x"))
    names = list_images(args.images)[: args.repeats + 1]
    photos = [cv2.resize(read_image(args.images / n), (w, h), interpolation=cv2.INTER_AREA) for n in names]
    extractors = {}
    for name in args.features.split(","):
        try:
            extractors[name] = get_extractor(name, 4096, args.device)
        except ExtractorUnavailable as e:
            print(f"skipping {name}: {e}")
    times: dict[str, list[float]] = {n: [] for n in extractors}
    feats = {}
    for i, photo in enumerate(photos):
        for name, ex in extractors.items():
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            feats[name] = ex(photo)
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            if i > 0:  # the first round warms up
                times[name].append(time.perf_counter() - t0)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{w}x{h}, {args.threads} threads, device {args.device}, load average {load:.1f}, "
          f"{len(photos) - 1} photos")
    print("| features | s per photo (median) | photos/s | keypoints |")
    print("|---|---|---|---|")
    for name, t in times.items():
        med = statistics.median(t)
        print(f"| {name} | {med:.3f} | {1 / med:.1f} | {len(feats[name]['keypoints'])} |")
    if args.profile:
        for name, ex in extractors.items():
            with torch.profiler.profile(record_shapes=True) as prof:
                ex(photos[0])
            print(f"\n{name}:\n" + prof.key_averages(group_by_input_shape=True).table(
                sort_by="self_cpu_time_total", row_limit=12))
    if args.device.startswith("cuda"):
        _, matcher = confs.resolve("mutual-nn")
        d = torch.nn.functional.normalize(torch.randn(2, 4096, 128, device=args.device), dim=-1)
        fn = matcher  # (desc0, desc1) -> matches0, scores0
        for _ in range(3):
            fn(d[0], d[1])
        torch.cuda.synchronize()
        t0, n = time.perf_counter(), 200
        for _ in range(n):
            fn(d[0], d[1])
        torch.cuda.synchronize()
        print(f"matching 4096 x 4096: {n / (time.perf_counter() - t0):.0f} pairs/s")


if __name__ == "__main__":
    main()
