"""Scale benchmark library: simulated surveys of growing size through every stage, timed.

Each stage runs as its own ``drkf-sfm`` sub-process, which reports its own peak RSS (VmHWM),
and a crash in one size does not end the benchmark. Wall and CPU time are both recorded: on a
shared machine wall time measures the neighbours too, CPU time (user + system) the work.
Growth exponents are least-squares slopes of log(time) against log(photos).
"""

from __future__ import annotations

import filecmp
import json
import logging
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UserError
from .simulate import SimConf, simulate
from .truth import pose_errors

logger = logging.getLogger(__name__)

FEATURE_ARGS = ["--features", "sift", "--resize-max", "640", "--max-keypoints", "1024",
                "--device", "cpu"]


@dataclass
class StageRun:
    stage: str
    photos: int
    wall_s: float
    cpu_s: float
    peak_rss_mb: float
    ok: bool
    extra: dict = field(default_factory=dict)


# The stage process writes its own high-water mark (VmHWM) at exit. wait4's ru_maxrss cannot be
# used: a child started by vfork + exec inherits the benchmark process's peak as its own.
_PROBE = ("import atexit, sys\n"
          "out = sys.argv.pop(1)\n"
          "def hwm():\n"
          "    kb = next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM'))\n"
          "    open(out, 'w').write(kb)\n"
          "atexit.register(hwm)\n"
          "from drkf_sfm.cli import main\n"
          "sys.exit(main(sys.argv[1:]))\n")


def run_stage(stage: str, photos: int, argv: list[str], log: Path) -> StageRun:
    """Run ``drkf-sfm ARGV`` in a sub-process and measure it: wall time, CPU time (its own and
    its waited-for children's) and the peak RSS of the stage process itself (an executor's
    workers are processes of their own and not included)."""
    hwm = log.with_name(f".{stage.replace('[', '_').replace(']', '')}.hwm")
    hwm.unlink(missing_ok=True)
    t0 = time.perf_counter()
    with open(log, "ab") as f:
        f.write(f"\n$ drkf-sfm {' '.join(argv)}\n".encode())
        f.flush()
        proc = subprocess.Popen([sys.executable, "-c", _PROBE, str(hwm), *argv], stdout=f,
                                stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    peak = int(hwm.read_text()) / 1024 if hwm.is_file() else float("nan")
    hwm.unlink(missing_ok=True)
    run = StageRun(stage, photos, round(wall, 2), round(usage.ru_utime + usage.ru_stime, 2),
                   round(peak, 1), proc.returncode == 0)
    logger.info("[%s] %d photos: %.1f s wall, %.1f s CPU, %.0f MB peak%s", stage, photos,
                run.wall_s, run.cpu_s, run.peak_rss_mb, "" if run.ok else " (FAILED)")
    return run


STAGES = ("extract", "pairs", "match")


def bench_size(n: int, root: Path, mappers: list[str], executor: str | None,
               seed: int = 0, camera_model: str = "PINHOLE",
               stages: tuple[str, ...] = STAGES) -> list[StageRun]:
    """Every stage on a simulated survey of ``n`` photos at 640x480 under ``root/n``; the
    database's cameras are ``camera_model`` (default the simulator's own, PINHOLE).
    ``stages``: those of ``STAGES`` to time; the others' files must be there from a run before."""
    base = root / f"survey_{n}"
    base.mkdir(parents=True, exist_ok=True)
    log = base / "bench.log"
    images = base / "images"
    t0, c0 = time.perf_counter(), time.process_time()
    truth = simulate(SimConf(photos=n, seed=seed), base)
    runs = [StageRun("simulate", n, round(time.perf_counter() - t0, 2),
                     round(time.process_time() - c0, 2), float("nan"), True)]
    feats, pairs, matches = base / "features.h5", base / "pairs.txt", base / "matches.h5"
    stage_argv = {
        "extract": ["extract", str(images), "-o", str(feats), "--overwrite", *FEATURE_ARGS],
        "pairs": ["pairs", str(images), "-o", str(pairs), "--num-neighbors", "10"],
        "match": ["match", "--features", str(feats), "--pairs", str(pairs), "-o", str(matches),
                  "--device", "cpu", "--overwrite"]}
    outputs = {"extract": feats, "pairs": pairs, "match": matches}
    for stage in STAGES:
        if stage in stages:
            runs.append(run_stage(stage, n, stage_argv[stage], log))
        elif not outputs[stage].is_file():
            raise UserError(f"{stage} is not run (--stages) and its output for {n} photos is "
                            f"not in {base}")
    if executor:
        for stage, argv in (
                ("extract", ["extract", str(images), "-o", str(base / "features_x.h5"),
                             "--overwrite", *FEATURE_ARGS]),
                ("match", ["match", "--features", str(feats), "--pairs", str(pairs), "-o",
                           str(base / "matches_x.h5"), "--device", "cpu", "--overwrite"])):
            r = run_stage(f"{stage}[{executor}]", n, argv + ["--executor", executor], log)
            ours, local = ((base / "features_x.h5", feats) if stage == "extract"
                           else (base / "matches_x.h5", matches))
            r.extra["byte_identical"] = filecmp.cmp(ours, local, shallow=False)
            runs.append(r)
    if not mappers:
        return runs
    db = base / "database.db"
    db.unlink(missing_ok=True)
    runs.append(run_stage("import", n, ["import", str(images), "--database", str(db),
                                        "--features", str(feats), "--matches", str(matches),
                                        "--pairs", str(pairs), "--camera-model", camera_model], log))
    for m in mappers:
        out = base / f"map_{m}"
        r = run_stage(f"map[{m}]", n, ["map", str(images), "--database", str(db), "-o", str(out),
                                       "--mapper", m], log)
        if r.ok and (out / "sparse" / "0").is_dir():
            import pycolmap

            rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
            err = pose_errors(rec, truth)
            r.extra.update(registered=err["registered"], total=err["total"],
                           reprojection_px=round(rec.compute_mean_reprojection_error(), 3),
                           position_median_m=round(err.get("position_m", {}).get("median", np.nan), 3),
                           position_rel_altitude=round(
                               err.get("position_rel_altitude", {}).get("median", np.nan), 5),
                           rotation_median_deg=round(err.get("rotation_deg", {}).get("median", np.nan), 3))
        runs.append(r)
    return runs


def exponents(runs: list[StageRun]) -> dict[str, dict[str, float]]:
    """Slope of log(time) vs log(photos) per stage (wall and CPU), over >= 2 sizes."""
    out = {}
    for stage in dict.fromkeys(r.stage for r in runs):
        rs = [r for r in runs if r.stage == stage and r.ok and r.cpu_s > 0]
        if len({r.photos for r in rs}) < 2:
            continue
        n = np.log([r.photos for r in rs])
        out[stage] = {k: round(float(np.polyfit(n, np.log([getattr(r, k) for r in rs]), 1)[0]), 3)
                      for k in ("wall_s", "cpu_s")}
    return out


def table(runs: list[StageRun]) -> str:
    """The runs as a Markdown table."""
    lines = ["| stage | photos | wall s | CPU s | peak RSS MB | notes |",
             "| --- | ---: | ---: | ---: | ---: | --- |"]
    for r in runs:
        notes = ", ".join(f"{k}={v}" for k, v in r.extra.items())
        lines.append(f"| {r.stage} | {r.photos} | {r.wall_s} | {r.cpu_s} | {r.peak_rss_mb} | "
                     f"{notes}{'' if r.ok else ' FAILED'} |")
    return "\n".join(lines)


def write_results(path: Path, runs: list[StageRun], meta: dict[str, Any]) -> None:
    from ..atomic import write_json

    write_json(path, {**meta, "runs": [r.__dict__ for r in runs], "exponents": exponents(runs)},
               indent=1)
    logger.info("results -> %s", path)


def read_runs(path: Path) -> list[StageRun]:
    """The runs of an earlier ``results.json``, so sizes measured apart share one table and fit."""
    try:
        return [StageRun(**r) for r in json.loads(Path(path).read_text())["runs"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UserError(f"{path} is not a scale benchmark's results.json ({e})") from None


def summary(runs: list[StageRun]) -> str:
    return table(runs) + "\n\ngrowth exponents (log time vs log photos):\n" + json.dumps(
        exponents(runs), indent=1)
