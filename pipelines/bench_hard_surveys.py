"""Hard simulated surveys with ground truth: what breaks real surveys, one row each.

Each survey is rendered by ``drkf-sfm simulate-survey`` (same ground, camera and flight as the
baseline, one difficulty changed), reconstructed by ``drkf-sfm reconstruct`` with the product's
defaults (but ``NEIGHBOURS`` GPS pairs per photo), and scored against its truth: photos registered, median camera position error after
the best similarity (m and share of the flying height), the verdict and its first reason, and
the map stage's time. Resumes: finished surveys and reconstructions are reused::

    python pipelines/bench_hard_surveys.py --output outputs/hard_surveys
    python pipelines/bench_hard_surveys.py --output outputs/hard_surveys --only rolling-shutter
    python pipelines/bench_hard_surveys.py --output outputs/hard_surveys --peer   # + pycolmap SIFT

``--peer`` also runs pycolmap's own SIFT pipeline (exhaustive matching, incremental mapping;
``pipelines/bench_sfm.py``'s peer) on each survey, so each row states our map stage's time (all
its retries and recovery rungs) against that whole pipeline's, measured in the same run.

Writes ``OUT/summary.json`` and ``OUT/summary.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("TQDM_MININTERVAL", "30")

from drkf_sfm.atomic import write_json, write_text  # noqa: E402
from drkf_sfm.sfm import reconstruct  # noqa: E402
from drkf_sfm.features.confs import DEFAULT as DEFAULT_FEATURES  # noqa: E402
from drkf_sfm.sim import SimConf, pose_errors, simulate  # noqa: E402

BASE = dict(photos=30, width=640, height=480, yaw_jitter=3.0, tilt_jitter=1.0, seed=7)
NEIGHBOURS = 12  # GPS pairs per photo (the default 20 is most of a 30-photo survey)
SURVEYS: dict[str, dict] = {
    "baseline": {},
    "rolling-shutter": {"rolling_shutter": 0.06, "speed": 15.0},
    # a slow readout on a fast drone: 2 m of motion during the readout, about 10 px
    "rolling-shutter-strong": {"rolling_shutter": 0.1, "speed": 20.0},
    "wide-lens": {"camera": "opencv", "k1": -0.08, "hfov": 84.0},
    "crop-rows": {"texture": "rows"},
    "low-overlap": {"overlap": 0.55, "sidelap": 0.45},
    "gps-noise-drift": {"gps_noise": (4.0, 8.0), "gps_altitude_drift": 30.0},
    "wrong-gps": {"wrong_gps": 3},
    "yaw-roll": {"yaw_jitter": 12.0, "tilt_jitter": 4.0},
    # everything at once: crop rows, low overlap, rolling shutter, yaw and roll, poor GPS
    "all-at-once": {"texture": "rows", "overlap": 0.55, "sidelap": 0.45, "rolling_shutter": 0.06,
                    "speed": 15.0, "yaw_jitter": 12.0, "tilt_jitter": 4.0, "gps_noise": (4.0, 8.0),
                    "gps_altitude_drift": 30.0, "wrong_gps": 2},
    # photos in groups of 2-4 shots of a longer flight (8 shots left out between groups), the
    # camera turned any way (yaw std 60 deg): neighbouring groups overlap only partly
    "groups-every-heading": {"groups": 8, "yaw_jitter": 60.0},
    # the same over a park: weak grass beside painted parking lines and autumn trees
    "park-groups-every-heading": {"groups": 8, "yaw_jitter": 60.0, "texture": "park"},
    # surveys meant to break the mapping, so the verdict is tried where a model is wrong or missing
    "snow": {"texture": "snow"},
    "strips-apart": {"overlap": 0.6, "sidelap": 0.0},
    "all-at-once-worse": {"texture": "rows", "overlap": 0.45, "sidelap": 0.3, "rolling_shutter": 0.1,
                          "speed": 20.0, "yaw_jitter": 20.0, "tilt_jitter": 6.0, "gps_noise": (8.0, 15.0),
                          "gps_altitude_drift": 60.0, "wrong_gps": 5},
}
# surveys reconstructed with settings of their own (the same photos as the survey named first)
CORRECTED = {"rolling-shutter-corrected": ("rolling-shutter", {"rolling_shutter_readout": 0.06}),
             "rolling-shutter-strong-corrected": ("rolling-shutter-strong",
                                                  {"rolling_shutter_readout": 0.1}),
             "groups-every-heading-gps-seeded": ("groups-every-heading", {"mapper": "gps-seeded"}),
             "park-groups-every-heading-gps-seeded": ("park-groups-every-heading",
                                                      {"mapper": "gps-seeded"})}
# a verdict is honest unless it says good about a model whose median camera error exceeds this
# many times the GPS prior's horizontal sigma (the verdict issue's gate)
HONEST_SIGMAS = 3.0


def run_one(name: str, out: Path, features: str, matcher: str, rerun: bool = False) -> dict:
    survey, settings = CORRECTED.get(name, (name, {}))
    conf = SimConf(**{**BASE, **SURVEYS[survey]})
    simulate(conf, out / survey / "survey", progress=False)
    folder = out / survey
    recon = folder / (f"recon-{features}-{matcher}" if survey == name
                      else f"recon-{name}-{features}-{matcher}")
    if rerun and recon.exists():
        import shutil
        shutil.rmtree(recon)
    t0 = time.perf_counter()
    rec = reconstruct.run(folder / "survey" / "images", recon, features=features, matcher=matcher,
                          device="cpu", num_neighbors=NEIGHBOURS, **settings)
    wall = time.perf_counter() - t0
    report = json.loads((recon / "report.json").read_text())
    err = pose_errors(recon / "sparse" / "0", folder / "survey" / "truth.json") if rec else {}
    v = report.get("verdict") or {}
    sigma_h = reconstruct.ReconstructConf().gps_std[0]
    median = (err.get("position_m") or {}).get("median")
    honest = v.get("verdict") != "good" or (median is not None and median <= HONEST_SIGMAS * sigma_h)
    return {"survey": name, "honest": honest, "changes": {**SURVEYS[survey], **settings},
            "photos": conf.photos,
            "registered": report.get("registered", 0),
            "placed_consistently": v.get("registered_consistent"),
            "position_median_m": median,
            "position_median_rel_altitude": (err.get("position_rel_altitude") or {}).get("median"),
            "reprojection_error_px": report.get("mean_reprojection_error_px"),
            "verdict": v.get("verdict"), "first_reason": (v.get("reasons") or [""])[0],
            "map_s": (report.get("timings_s") or {}).get("map"), "wall_s": round(wall, 1)}


def run_peer(name: str, out: Path, rerun: bool = False) -> dict:
    """pycolmap SIFT's whole pipeline on the survey: its wall time and photos registered."""
    from drkf_sfm.bench.sfm_compare.compare import BenchOptions, run

    summary = run(out / name / "survey" / "images", out / name / "colmap-sift",
                  BenchOptions(skip_ours=True, peer_matching="exhaustive", device="cpu", overwrite=rerun))
    row = summary["pipelines"][0]
    # the same measure as ours: its largest model against the truth, after a similarity
    model = Path(row.get("folder") or "") / "sparse" / "0"
    err = pose_errors(model, out / name / "survey" / "truth.json") if model.is_dir() else {}
    return {"peer_wall_s": row.get("wall_s"), "peer_registered": row.get("registered"),
            "peer_position_median_m": (err.get("position_m") or {}).get("median")}


def _f(value, spec: str, suffix: str = "", scale: float = 1.0) -> str:
    return "" if value is None else f"{value * scale:{spec}}{suffix}"


def markdown(rows: list[dict]) -> str:
    head = ("| survey | features | registered | placed (GPS) | position error, median | "
            "of flying height | reproj. px | verdict | honest | map s | pycolmap SIFT s (registered) | "
            "map / pycolmap | pycolmap position error, median |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    body = ""
    for r in rows:
        verdict = f"{r['verdict']}" + (f": {r['first_reason']}" if r["first_reason"] else "")
        body += (f"| {r['survey']} | {r.get('features', 'drkf')} | {r['registered']}/{r['photos']} | "
                 f"{r['placed_consistently']} | {_f(r['position_median_m'], '.2f', ' m')} | "
                 f"{_f(r['position_median_rel_altitude'], '.2f', ' %', 100)} | "
                 f"{_f(r['reprojection_error_px'], '.2f')} | {verdict} | "
                 f"{'' if r.get('honest') is None else 'yes' if r['honest'] else '**no**'} | {_f(r['map_s'], '.0f')} | "
                 f"{_f(r.get('peer_wall_s'), '.0f')}"
                 + (f" ({r['peer_registered']}/{r['photos']})" if r.get("peer_registered") is not None else "")
                 + f" | {_f(r.get('map_over_peer'), '.2f', 'x')} "
                 f"| {_f(r.get('peer_position_median_m'), '.2f', ' m')} |\n")
    return head + body


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--output", type=Path, default=Path("outputs/hard_surveys"))
    p.add_argument("--only", default=None, help="comma-separated survey names")
    p.add_argument("--features", default=DEFAULT_FEATURES)
    p.add_argument("--matcher", default="auto", help="default auto: the one reconstruct picks")
    p.add_argument("--peer", action="store_true", help="also run pycolmap's SIFT pipeline on each survey")
    p.add_argument("--rerun", action="store_true",
                   help="reconstruct again from scratch (timings measured in this invocation)")
    args = p.parse_args()
    every = [*SURVEYS, *CORRECTED]
    names = args.only.split(",") if args.only else every
    unknown = [n for n in names if n not in every]
    if unknown:
        p.error(f"unknown survey {', '.join(unknown)}; choose from {', '.join(every)}")
    summary_path = args.output / "summary.json"
    old = json.loads(summary_path.read_text()) if summary_path.is_file() else {"rows": []}
    rows = {(r["survey"], r.get("features", "drkf")): r for r in old["rows"]}
    for name in names:
        row = run_one(name, args.output, args.features, args.matcher, args.rerun)
        row["features"] = args.features
        if args.peer:
            row.update(run_peer(CORRECTED.get(name, (name,))[0], args.output, args.rerun))
            if row["map_s"] and row["peer_wall_s"]:
                row["map_over_peer"] = round(row["map_s"] / row["peer_wall_s"], 3)
        rows[(name, args.features)] = row
        print(json.dumps(row), flush=True)
        ordered = [rows[k] for k in sorted(rows, key=lambda k: (every.index(k[0]), k[1]))]
        write_json(summary_path, {"command": "python pipelines/bench_hard_surveys.py " + " ".join(sys.argv[1:]),
                                  "base": BASE, "rows": ordered})
        write_text(args.output / "summary.md", markdown(ordered))
    return 0


if __name__ == "__main__":
    sys.exit(main())
