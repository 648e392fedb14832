"""Where incremental mapping spends its time, from COLMAP's own log.

    drkf-sfm map IMAGES --database DB -o OUT --verbose 2> map.log     # with GPS priors
    drkf-sfm map IMAGES --database DB -o OUT2 --verbose --no-priors 2> map2.log
    python pipelines/profile_mapping.py map.log map2.log

COLMAP logs a header line before each step (``Retriangulation and Global bundle adjustment``,
``Registering image #...``, ...); the time from one header to the next is charged to the first,
so "register image" includes the new image's triangulation and local bundle adjustment (COLMAP
4 logs no header for those). The table
gives seconds and counts per step for each log, so the cost of GPS priors shows up as the step
that grows.

With ``GLOG_v=2`` in the environment of the ``map`` run, COLMAP also logs Ceres' report of
every bundle adjustment; ``--adjustments`` then adds a table of them per step (count, seconds,
iterations, and how many stopped at the iteration cap rather than converging):

    GLOG_v=2 drkf-sfm map IMAGES --database DB -o OUT --verbose > map.log 2>&1
    python pipelines/profile_mapping.py --adjustments map.log
"""

from __future__ import annotations

import argparse
import re
from collections import defaultdict
from datetime import datetime
from pathlib import Path

_LINE = re.compile(r"[IWEF](\d{8} \d{2}:\d{2}:\d{2}\.\d{6}) +\d+ (\S+?):\d+\] (.*)$")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_STEPS = (("Global bundle adjustment", "global BA"), ("Local bundle adjustment", "local BA"),
          ("Registering image", "register image"), ("Retriangulation", "retriangulation"),
          ("Initializing with image pair", "initial pair"), ("Finding good initial image pair",
                                                             "initial pair"),
          ("Extracting colors", "colors"), ("Loading database", "load database"))


def profile(log: Path) -> tuple[dict[str, float], dict[str, int], float]:
    """(seconds per step, count per step, total seconds) of one COLMAP log."""
    seconds: dict[str, float] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)
    step, last, first = "other", None, None
    for raw in log.read_text(errors="replace").splitlines():
        m = _LINE.search(_ANSI.sub("", raw).strip())  # after a progress bar on the same line
        if not m:
            continue
        t = datetime.strptime(m.group(1), "%Y%m%d %H:%M:%S.%f")
        first = first or t
        if last is not None:
            seconds[step] += (t - last).total_seconds()
        last = t
        for key, name in _STEPS:
            if key in m.group(3):
                step = name
                counts[name] += 1
                break
    total = (last - first).total_seconds() if first and last else 0.0
    return seconds, counts, total


_REPORT = re.compile(r"\] (.*) report$")
_FIELD = re.compile(r"^\s*(Iterations|Time|Termination) : (\S+)")


def adjustments(log: Path) -> dict[str, list[float]]:
    """Ceres reports per "step: kind" -> [count, seconds, iterations, not converged]."""
    out: dict[str, list[float]] = defaultdict(lambda: [0, 0.0, 0, 0])
    lines = _ANSI.sub("", log.read_text(errors="replace")).replace("\r", "\n").splitlines()
    step = "other"
    for i, raw in enumerate(lines):
        m = _LINE.search(raw.strip())
        if m:
            step = next((name for key, name in _STEPS if key in m.group(3)), step)
        r = _REPORT.search(raw)
        if not r or "Pose refinement" in r.group(1):
            continue
        fields = dict(f.groups() for f in map(_FIELD.match, lines[i + 1:i + 10]) if f)
        row = out[f"{step}: {r.group(1)}"]
        row[0] += 1
        row[1] += float(fields.get("Time", 0))
        row[2] += int(fields.get("Iterations", 0))
        row[3] += fields.get("Termination") == "NO_CONVERGENCE"
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--adjustments", action="store_true",
                    help="also tabulate Ceres' reports (the map run needs GLOG_v=2)")
    args = ap.parse_args()
    results = [profile(p) for p in args.logs]
    steps = sorted({s for sec, _, _ in results for s in sec}, key=lambda s: -results[0][0].get(s, 0))
    print("| step | " + " | ".join(p.name for p in args.logs) + " |")
    print("|---|" + "---:|" * len(args.logs))
    for s in steps:
        print(f"| {s} | " + " | ".join(f"{sec.get(s, 0):.1f} s ({cnt.get(s, 0)})"
                                      for sec, cnt, _ in results) + " |")
    print("| total | " + " | ".join(f"{t:.1f} s" for _, _, t in results) + " |")
    if args.adjustments:
        tables = [adjustments(p) for p in args.logs]
        print("\n| bundle adjustments: count, s, iterations, at the cap | "
              + " | ".join(p.name for p in args.logs) + " |")
        print("|---|" + "---:|" * len(args.logs))
        for k in sorted({k for t in tables for k in t}, key=lambda k: -tables[0].get(k, [0, 0])[1]):
            print(f"| {k} | " + " | ".join(
                "{:.0f}, {:.1f} s, {:.0f}, {:.0f}".format(*t[k]) if k in t else "-"
                for t in tables) + " |")


if __name__ == "__main__":
    main()
