"""Side-by-side SfM acceptance benchmark: our pipeline vs pycolmap's own SIFT pipeline.

    python pipelines/bench_sfm.py IMAGES --output OUTDIR [--features drkf-v3]
        [--peer-matching exhaustive|spatial|both] [--no-priors-too] [--overwrite]

On the same photos, in one invocation:

* ``ours``: ``drkf_sfm.sfm.reconstruct.main`` with ``--features`` and GPS pose priors
  (``ours-no-priors`` too with ``--no-priors-too``: same features, no priors, so that the
  priors can be seen not to bend the geometry);
* ``colmap-<matching>``: pycolmap's SIFT (CPU) -> exhaustive and/or spatial matching ->
  incremental mapping (2 threads, seed 0, no priors), then geo-registered to the same EXIF GPS
  in the same local ENU frame with *our* ``drkf_sfm.sfm.georef`` code.

Each pipeline writes into ``OUTDIR/<name>/`` (model, report.json, overview.png, bench.json);
``OUTDIR/summary.json`` and ``OUTDIR/summary.md`` hold the comparison. A re-run reuses
every finished pipeline (and the peer's finished stages) unless ``--overwrite``; timings are
those of the run that did the work. The benchmark is ``drkf_sfm.bench.sfm_compare``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

# before torch is imported (by our extractors): busy-waiting OpenMP threads make timings
# erratic on a shared 2-core machine, and tqdm bars would flood a log file.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("TQDM_MININTERVAL", "30")

from drkf_sfm.bench.sfm_compare import PEER_MATCHING, BenchOptions, run  # noqa: E402
from drkf_sfm.bench.sfm_compare.common import log  # noqa: E402
from drkf_sfm.bench.tables import sfm_summary_markdown  # noqa: E402
from drkf_sfm.errors import UserError  # noqa: E402
from drkf_sfm.features.confs import DEFAULT as DEFAULT_FEATURES  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("images", type=Path, help="folder of photos (with EXIF GPS)")
    p.add_argument("--output", "-o", type=Path, required=True, help="benchmark output folder")
    p.add_argument("--features", default=DEFAULT_FEATURES,
                   help="our feature conf (default %(default)s, reconstruct's)")
    p.add_argument("--matcher", default="auto",
                   help="our matcher conf (default auto: the one reconstruct picks for the features)")
    p.add_argument("--peer-matching", choices=(*PEER_MATCHING, "both", "none"),
                   default="exhaustive", help="pycolmap matching of the peer (default "
                   "%(default)s; 'none' runs no peer)")
    p.add_argument("--no-priors-too", action="store_true",
                   help="also run our pipeline without GPS priors")
    p.add_argument("--skip-ours", action="store_true",
                   help="run only the peer(s) now (a later run without it adds ours)")
    p.add_argument("--num-neighbors", type=int, default=20, help="our GPS pairs")
    p.add_argument("--max-keypoints", type=int, default=4096, help="our keypoints")
    p.add_argument("--resize-max", type=int, default=1600)
    p.add_argument("--device", default="auto", help="our extraction/matching device")
    p.add_argument("--peer-max-features", type=int, default=8192,
                   help="COLMAP SIFT features per image (default: COLMAP's %(default)s)")
    p.add_argument("--spatial-neighbors", type=int, default=50,
                   help="spatial matching neighbours (default: COLMAP's %(default)s)")
    p.add_argument("--spatial-max-distance", type=float, default=100.0,
                   help="spatial matching radius in m (default: COLMAP's %(default)s)")
    p.add_argument("--overwrite", action="store_true", help="redo every pipeline")
    args = p.parse_args(argv)

    logging.basicConfig(level=logging.INFO, format="  %(name)s: %(message)s")
    for noisy in ("matplotlib", "PIL", "h5py"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    options = BenchOptions(
        features=args.features, matcher=args.matcher, peer_matching=args.peer_matching,
        no_priors_too=args.no_priors_too, skip_ours=args.skip_ours,
        num_neighbors=args.num_neighbors, max_keypoints=args.max_keypoints,
        resize_max=args.resize_max, device=args.device,
        peer_max_features=args.peer_max_features, spatial_neighbors=args.spatial_neighbors,
        spatial_max_distance=args.spatial_max_distance, overwrite=args.overwrite)
    command = " ".join(["python", *sys.argv] if argv is None else ["bench_sfm.main", *argv])
    try:
        summary = run(args.images, args.output, options, command)
    except UserError as e:
        print(f"bench_sfm: error: {e}", file=sys.stderr)
        return 2
    print(sfm_summary_markdown(summary))
    log(f"summary: {args.output / 'summary.md'} ({summary['this_invocation_s']:.0f} s this run)")
    rows = summary["pipelines"]
    return 0 if rows and all(r["complete"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
