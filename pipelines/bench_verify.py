"""Geometric verification: time per pair and inliers kept, per RANSAC setting and match filter.

    python pipelines/bench_verify.py OUT [--pairs 120] [--variants NAME ...]
    python pipelines/bench_verify.py OUT --final DIR --trials 2000   # then: drkf-sfm map ... --database DIR/database.db -o DIR
    python pipelines/bench_verify.py OUT --final DIR --variant "dyn multiplier 1"

``OUT`` is a ``reconstruct`` output folder (``database.db``, ``features.h5``, ``matches.h5``).
A fixed sample of the pairs its database holds matches for is verified with pycolmap's ``estimate_two_view_geometry`` (the
call ``sfm.database.verify`` makes) under each variant below; the figures are seconds per pair
on one thread, pairs verified, and inliers as a fraction of the current default's (summed over
the sample). Filters drop matches before RANSAC by descriptor distance (mutual NN scores are
``1 - d^2 / 4``). This measures cost and a proxy of quality; a change of the default is judged
by the final model: ``--final DIR`` copies OUT's database to DIR, verifies all its pairs again
with ``--trials`` or a ``--variant``'s RANSAC settings (the way ``reconstruct`` does, on all
cores, timed) and leaves the mapping to
``drkf-sfm map`` on that database, so the two models can be compared.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import drkf_sfm  # noqa: F401  (before pycolmap: see drkf_sfm/_zlib.py)
import numpy as np
import pycolmap

from drkf_sfm.features import h5io
from drkf_sfm.sfm.database import VERIFY_OPTIONS, two_view_options, verify

VARIANTS = {
    "default": ({}, None),
    "trials 20000": ({"max_num_trials": 20000}, None),
    "trials 2000": ({"max_num_trials": 2000}, None),
    "trials 1000": ({"max_num_trials": 1000}, None),
    # the trial count RANSAC itself computes for 99.9 % confidence (the default since
    # 6101971), and pycolmap's three times it (the default before): named, so that commands
    # comparing the two mean the same whatever the default is
    "dyn multiplier 1": ({"dyn_num_trials_multiplier": 1.0}, None),
    "dyn multiplier 3": ({"dyn_num_trials_multiplier": 3.0}, None),
    "confidence 0.99": ({"confidence": 0.99}, None),
    "d <= 1.0": ({}, 1.0),
    "d <= 0.9": ({}, 0.9),
    "d <= 0.8": ({}, 0.8),
    "d <= 0.9, trials 2000": ({"max_num_trials": 2000}, 0.9),
}


def load(out: Path, n: int, seed: int = 0):
    """A seeded sample of ``n`` of the database's matched pairs (the pairs ``verify`` checks):
    cameras, keypoints as imported, and the matches with their scores from matches.h5."""
    with pycolmap.Database.open(str(out / "database.db")) as db:
        images = {im.image_id: im for im in db.read_all_images()}
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        pair_ids, _ = db.read_all_matches()
        pick = np.random.default_rng(seed).choice(len(pair_ids), min(n, len(pair_ids)), replace=False)
        pairs = [pycolmap.pair_id_to_image_pair(pair_ids[i]) for i in sorted(pick)]
        points = {i: np.asarray(db.read_keypoints(i)[:, :2], np.float64)
                  for i in {i for pair in pairs for i in pair}}
    jobs = []
    for i1, i2 in pairs:
        m, s = h5io.read_matches(out / "matches.h5", images[i1].name, images[i2].name)
        jobs.append((cameras[images[i1].camera_id], points[i1], cameras[images[i2].camera_id],
                     points[i2], m.astype(np.uint32), s))
    return jobs


def essential_first(c1, p1, c2, p2, m, tvg) -> pycolmap.TwoViewGeometry:
    """COLMAP's calibrated two-view estimate without its fundamental-matrix RANSAC: the
    essential matrix (cameras with a focal prior) and the homography that flags planar or
    panoramic pairs; the full ``estimate_two_view_geometry`` when E finds too few inliers.

    What is left out is COLMAP's E/F inlier comparison, which only matters when a focal prior
    is wrong; its cost is about 40 % of a pair's verification.
    """
    x1, x2 = p1[m[:, 0]], p2[m[:, 1]]
    if c1.has_prior_focal_length and c2.has_prior_focal_length:
        E = pycolmap.estimate_essential_matrix(x1, x2, c1, c2, tvg.ransac)
        if E is not None and E["num_inliers"] >= tvg.min_num_inliers:
            H = pycolmap.estimate_homography_matrix(x1, x2, tvg.ransac)
            h_inliers = H["num_inliers"] if H is not None else 0
            planar = h_inliers / E["num_inliers"] > tvg.max_H_inlier_ratio
            Config = pycolmap.TwoViewGeometryConfiguration
            mask = np.asarray(H["inlier_mask"] if planar and h_inliers > E["num_inliers"]
                              else E["inlier_mask"], bool).reshape(-1)
            return pycolmap.TwoViewGeometry(
                config=Config.PLANAR_OR_PANORAMIC if planar else Config.CALIBRATED,
                E=E["E"], H=H["H"] if H is not None else np.eye(3),
                inlier_matches=np.ascontiguousarray(m[mask]),
                cam2_from_cam1=E["cam2_from_cam1"])
    return pycolmap.estimate_two_view_geometry(c1, p1, c2, p2, np.ascontiguousarray(m), tvg)


# variants that replace the estimate itself (same RANSAC options as the default)
ESTIMATORS = {"E and H only": essential_first}
VARIANTS.update({name: ({}, None) for name in ESTIMATORS})


def run(jobs, ransac: dict, max_distance: float | None,
        estimate=None) -> tuple[float, int, np.ndarray]:
    estimate = estimate or (lambda c1, p1, c2, p2, m, tvg: pycolmap.estimate_two_view_geometry(
        c1, p1, c2, p2, np.ascontiguousarray(m), tvg))
    tvg = two_view_options(0, **ransac)
    inliers = np.zeros(len(jobs), int)
    t = time.perf_counter()
    for k, (c1, p1, c2, p2, m, s) in enumerate(jobs):
        if max_distance is not None:
            m = m[s >= 1 - max_distance ** 2 / 4]
        if len(m) < tvg.min_num_inliers:
            continue
        g = estimate(c1, p1, c2, p2, m, tvg)
        inliers[k] = len(g.inlier_matches) if len(g.inlier_matches) >= tvg.min_num_inliers else 0
    return (time.perf_counter() - t) / len(jobs), int((inliers > 0).sum()), inliers


def reverify(out: Path, target: Path, ransac: dict) -> dict:
    """OUT's database with every pair verified again with the RANSAC options ``ransac`` (on
    top of the default's), in ``target``."""
    target.mkdir(parents=True, exist_ok=True)
    db = target / "database.db"
    shutil.copyfile(out / "database.db", db)
    with pycolmap.Database.open(str(db)) as d:
        d.clear_two_view_geometries()
    t = time.perf_counter()
    pairs, inliers = verify(db, **ransac)
    record = {"source": str(out), "ransac": {**VERIFY_OPTIONS, **ransac}, "verified_pairs": pairs,
              "inlier_matches": inliers, "verify_s": round(time.perf_counter() - t, 1)}
    (target / "verify.json").write_text(json.dumps(record, indent=1))
    return record


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("output", type=Path, help="a reconstruct output folder")
    p.add_argument("--pairs", type=int, default=120)
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--final", type=Path, metavar="DIR",
                   help="write a re-verified copy of the database to DIR instead")
    p.add_argument("--trials", type=int, default=None, help="RANSAC trial cap of --final")
    # --final re-verifies through sfm.database.verify: only variants that change RANSAC settings
    p.add_argument("--variant", choices=[n for n, (_, d) in VARIANTS.items()
                                         if d is None and n not in ESTIMATORS],
                   default=None, help="RANSAC settings of --final (a variant above)")
    args = p.parse_args()
    if args.final is not None:
        ransac = dict(VARIANTS[args.variant][0]) if args.variant else {}
        if args.trials is not None:
            ransac["max_num_trials"] = args.trials
        print(reverify(args.output, args.final, ransac))
        return
    jobs = load(args.output, args.pairs)
    counts = [len(j[4]) for j in jobs]
    print(f"{len(jobs)} pairs, median {np.median(counts):.0f} matches; default RANSAC {dict(VERIFY_OPTIONS)}")
    base = None
    print("| variant | s per pair | pairs verified | inliers vs default | pairs losing > 10 % |")
    print("|---|---|---|---|---|")
    for name in args.variants:
        ransac, dist = VARIANTS[name]
        sec, ok, inl = run(jobs, ransac, dist, ESTIMATORS.get(name))
        if base is None:
            base = inl if name == "default" else run(jobs, {}, None)[2]
        lose = int(((base > 0) & (inl < 0.9 * base)).sum())
        print(f"| {name} | {sec:.3f} | {ok}/{len(jobs)} | {inl.sum() / max(base.sum(), 1):.3f} | {lose} |",
              flush=True)


if __name__ == "__main__":
    main()
