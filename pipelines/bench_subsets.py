"""Small neighbouring subsets of each survey: ours against pycolmap's own SIFT pipeline.

    python pipelines/bench_subsets.py ../shared/datasets/{caliterra,seneca,lewis}/images \
        --sizes 4 8 12 --output outputs/subsets

For each survey and size, the photos nearest (by GPS) to the survey's middle photo, at full
size; ``reconstruct`` with its defaults and pycolmap's SIFT (exhaustive, incremental). Writes
OUTPUT/results.json (one row per survey and size, kept across runs) and prints the table.
Library code: ``drkf_sfm.bench.sfm_compare.subsets``.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import drkf_sfm  # noqa: F401  (before pycolmap: see drkf_sfm/_zlib.py)
from drkf_sfm.bench.sfm_compare import subsets


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("images", type=Path, nargs="+", help="photo folders, one per survey")
    p.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 12])
    p.add_argument("--output", type=Path, default=Path("outputs/subsets"))
    p.add_argument("--side", type=int, help="re-encode the photos at this long side (px)")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    path = args.output / "results.json"
    done = json.loads(path.read_text()) if path.is_file() else {}
    for images in args.images:
        survey = images.parent.name if images.name == "images" else images.name
        for n in args.sizes:
            key = f"{survey}/{n}"
            if key not in done:
                row = subsets.run_subset(images, n, args.output / survey / str(n), args.side)
                done[key] = {"survey": survey, **row}
                args.output.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(done, indent=1))
            print(subsets.markdown([done[key]]).splitlines()[-1], flush=True)
    print(subsets.markdown(list(done.values())))


if __name__ == "__main__":
    main()
