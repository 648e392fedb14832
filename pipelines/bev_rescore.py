"""Check that bev-eval's per-pair records reproduce from the cached features alone.

    python pipelines/bev_rescore.py BEV CACHE --features drkf [--every K] [--workers W]

Links the method's cached features (``CACHE/FINGERPRINT/*.npz``) into a fresh cache, scores
every K-th pair of BEV again (pairs are sorted by rotation bin, so this samples every bin,
real and synthetic) through ``bench.bev.evaluate`` (matching, RANSAC, pose errors
and match precision recomputed; no picture is extracted again) and compares every record with
the one the original run cached in ``CACHE/FINGERPRINT/pairs.jsonl``. Prints how many are
identical and the first differences; exits 1 if any record differs or is missing.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from drkf_sfm.bench import bev
from drkf_sfm.bench.feature_store import store_folder
from drkf_sfm.errors import UserError
from drkf_sfm.features.extractors import get_extractor


def _subset(bev_dir: Path, target: Path, every: int) -> Path:
    """A BEV folder in ``target`` with every ``every``-th pair of ``bev_dir``: its bev.json, and
    links to the original pictures and depth maps (the cache keys hash the files' bytes)."""
    target.mkdir(parents=True)
    for entry in bev_dir.iterdir():
        if entry.name != bev.BEV_JSON:
            (target / entry.name).symlink_to(entry.resolve())
    data = json.loads((bev_dir / bev.BEV_JSON).read_text())
    data["pairs"] = data["pairs"][::every]
    (target / bev.BEV_JSON).write_text(json.dumps(data))
    return target


def rescore(bev_dir: Path, cache: Path, method: str, every: int, workers: int | None,
            max_keypoints: int = 4096) -> tuple[int, list[str]]:
    """(records compared, differences) between a fresh scoring from cached features and the
    records cached by the original run."""
    extractor = get_extractor(method, max_keypoints=max_keypoints, device="cpu")
    original = store_folder(cache, extractor.fingerprint)
    cached = bev.cached_records(original)
    with tempfile.TemporaryDirectory(prefix="bev-rescore-") as tmp:
        fresh_cache = Path(tmp) / "cache"
        fresh = store_folder(fresh_cache, extractor.fingerprint)
        fresh.mkdir(parents=True)
        for f in original.glob("*.npz"):  # only read: links, not copies of every picture's file
            (fresh / f.name).symlink_to(f.resolve())

        def no_extraction(image):
            raise AssertionError("a picture missing from the cache would be extracted")
        no_extraction.fingerprint = extractor.fingerprint
        no_extraction.thread_safe = True
        subset = _subset(bev_dir, Path(tmp) / "bev", every)
        bev.evaluate(subset, [(method, no_extraction)], Path(tmp) / "results",
                     max_keypoints=max_keypoints, plot=False,
                     cache_dir=fresh_cache, workers=workers)
        again = bev.cached_records(fresh)
    diffs = []
    for key, rec in again.items():
        if key not in cached:
            diffs.append(f"{key}: not in the original cache")
        elif cached[key] != rec:
            diffs.append(f"{key}: {json.dumps(cached[key])} != {json.dumps(rec)}")
    return len(again), diffs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bev", type=Path, help="BEV folder")
    p.add_argument("cache", type=Path, help="the --cache-dir of the original bev-eval")
    p.add_argument("--features", required=True, help="one method, e.g. drkf")
    p.add_argument("--every", type=int, default=1, help="every K-th pair (default all)")
    p.add_argument("--max-keypoints", type=int, default=4096, help="as the original bev-eval")
    p.add_argument("--workers", type=int, default=None, help="pairs scored at once")
    args = p.parse_args(argv)
    try:
        if args.every < 1:
            raise UserError(f"--every must be at least 1, not {args.every}")
        n, diffs = rescore(args.bev, args.cache, args.features, args.every, args.workers,
                           args.max_keypoints)
    except UserError as e:
        raise SystemExit(f"bev_rescore: error: {e}") from None
    print(f"{args.features}: {n - len(diffs)} of {n} records identical to the cached ones")
    for d in diffs[:5]:
        print("  " + d)
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
