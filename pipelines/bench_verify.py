"""Geometric verification: time per pair and inliers kept, per RANSAC setting and match filter.

    python pipelines/bench_verify.py OUT [--pairs 120] [--threads 1]

``OUT`` is a ``reconstruct`` output folder (``database.db``, ``features.h5``, ``matches.h5``).
A fixed sample of its pairs is verified with pycolmap's ``estimate_two_view_geometry`` (the
call ``sfm.database.verify`` makes) under each variant below; the figures are seconds per pair
on one thread, pairs verified, and inliers as a fraction of the current default's (summed over
the sample). Filters drop matches before RANSAC by descriptor distance (mutual NN scores are
``1 - d^2 / 4``). This measures cost and a proxy of quality; a change of the default is judged
by the final model (``pipelines/bench_sfm.py``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import drkf_sfm  # noqa: F401  (before pycolmap: see drkf_sfm/_zlib.py)
import numpy as np
import pycolmap

from drkf_sfm.features import h5io
from drkf_sfm.sfm.database import VERIFY_OPTIONS, two_view_options

VARIANTS = {
    "default": ({}, None),
    "trials 20000": ({"max_num_trials": 20000}, None),
    "trials 2000": ({"max_num_trials": 2000}, None),
    "trials 1000": ({"max_num_trials": 1000}, None),
    "d <= 1.0": ({}, 1.0),
    "d <= 0.9": ({}, 0.9),
    "d <= 0.8": ({}, 0.8),
    "d <= 0.9, trials 2000": ({"max_num_trials": 2000}, 0.9),
}


def load(out: Path, n: int, seed: int = 0):
    with pycolmap.Database.open(str(out / "database.db")) as db:
        images = {im.name: im for im in db.read_all_images()}
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        points = {name: np.asarray(db.read_keypoints(im.image_id)[:, :2], np.float64)
                  for name, im in images.items()}
    pairs = [tuple(line.split()) for line in (out / "pairs.txt").read_text().splitlines() if line.strip()]
    seen, uniq = set(), []
    for a, b in pairs:
        if frozenset((a, b)) not in seen and a in images and b in images:
            seen.add(frozenset((a, b)))
            uniq.append((a, b))
    rng = np.random.default_rng(seed)
    sample = [uniq[i] for i in sorted(rng.choice(len(uniq), min(n, len(uniq)), replace=False))]
    jobs = []
    for a, b in sample:
        m, s = h5io.read_matches(out / "matches.h5", a, b)
        jobs.append((cameras[images[a].camera_id], points[a], cameras[images[b].camera_id],
                     points[b], m.astype(np.uint32), s))
    return jobs


def run(jobs, ransac: dict, max_distance: float | None) -> tuple[float, int, np.ndarray]:
    tvg = two_view_options(0, **ransac)
    inliers = np.zeros(len(jobs), int)
    t = time.perf_counter()
    for k, (c1, p1, c2, p2, m, s) in enumerate(jobs):
        if max_distance is not None:
            m = m[s >= 1 - max_distance ** 2 / 4]
        if len(m) < tvg.min_num_inliers:
            continue
        g = pycolmap.estimate_two_view_geometry(c1, p1, c2, p2, np.ascontiguousarray(m), tvg)
        inliers[k] = len(g.inlier_matches) if len(g.inlier_matches) >= tvg.min_num_inliers else 0
    return (time.perf_counter() - t) / len(jobs), int((inliers > 0).sum()), inliers


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("output", type=Path, help="a reconstruct output folder")
    p.add_argument("--pairs", type=int, default=120)
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    args = p.parse_args()
    jobs = load(args.output, args.pairs)
    ratios = [len(j[4]) for j in jobs]
    print(f"{len(jobs)} pairs, median {np.median(ratios):.0f} matches; default RANSAC {dict(VERIFY_OPTIONS)}")
    base = None
    print("| variant | s per pair | pairs verified | inliers vs default | pairs losing > 10 % |")
    print("|---|---|---|---|---|")
    for name in args.variants:
        ransac, dist = VARIANTS[name]
        sec, ok, inl = run(jobs, ransac, dist)
        if base is None:
            base = inl if name == "default" else run(jobs, {}, None)[2]
        lose = int(((base > 0) & (inl < 0.9 * base)).sum())
        print(f"| {name} | {sec:.3f} | {ok}/{len(jobs)} | {inl.sum() / max(base.sum(), 1):.3f} | {lose} |",
              flush=True)


if __name__ == "__main__":
    main()
