"""Scale benchmark: simulated 640x480 surveys through extract, pairs, match (and mapping).

    python pipelines/bench_scale.py --output runs/scale
    python pipelines/bench_scale.py --sizes 25 50 100 --map-max 100 --executor dask
    python pipelines/bench_scale.py --output runs/scale --sizes 10000 --stages match   # again, features kept
    python pipelines/bench_scale.py --sizes --include runs/scale/results.json \
        runs/scale10k/results.json                 # one table and fit over earlier runs

Per stage and size: wall time, CPU time and peak RSS (each stage a sub-process), the growth
exponent of each stage, and for sizes up to --map-max the three mappers with their pose error
against the simulator's truth. Library code: ``drkf_sfm.sim.scale``.
"""

from __future__ import annotations

import argparse
import logging
import subprocess
from pathlib import Path

from drkf_sfm.errors import UserError
from drkf_sfm.sfm.mapping import MAPPERS
from drkf_sfm.sim import scale


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--output", type=Path, default=Path("runs/scale"))
    p.add_argument("--sizes", type=int, nargs="*", default=[100, 500, 2000, 10000],
                   help="survey sizes to run (none: only print the --include runs)")
    p.add_argument("--map-max", type=int, default=2000,
                   help="map (all mappers) only the surveys up to this size")
    p.add_argument("--mappers", nargs="+", choices=MAPPERS, default=list(MAPPERS))
    p.add_argument("--camera-model", default="PINHOLE",
                   help="camera model of the database (PINHOLE: the simulator's own)")
    p.add_argument("--executor", choices=("dask", "ray"), default=None,
                   help="also run extract and match on this engine's local cluster")
    p.add_argument("--stages", nargs="+", choices=scale.STAGES, default=list(scale.STAGES),
                   help="stages to time (the others' files must be there from an earlier run)")
    p.add_argument("--include", type=Path, nargs="+", default=[], metavar="RESULTS_JSON",
                   help="earlier results.json files whose runs join this table and the fit")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    try:
        runs = [r for path in args.include for r in scale.read_runs(path)]
    except UserError as e:
        p.error(str(e))
    for n in args.sizes:
        try:
            runs += scale.bench_size(n, args.output, args.mappers if n <= args.map_max else [],
                                     args.executor, camera_model=args.camera_model,
                                     stages=tuple(args.stages))
        except UserError as e:
            p.error(str(e))
        scale.write_results(args.output / "results.json", runs,
                            {"commit": commit, "sizes": args.sizes,
                             "camera_model": args.camera_model, "stages": args.stages,
                             "include": [str(path) for path in args.include]})
    print(scale.summary(runs))


if __name__ == "__main__":
    main()
