"""How the GPS pose priors' weight changes the shape of the model, against simulated truth.

Takes the hard surveys that ``pipelines/bench_hard_surveys.py`` made (their photos, truth and
our features and matches, which are reused), and maps each again with the priors' standard
deviation changed, or without priors (the model is then placed on the GPS by a similarity, as
pycolmap's own pipeline is). Each row: photos registered and the median camera position error
after the best similarity (the hard bench's measure), beside pycolmap SIFT's from that bench::

    python pipelines/bench_hard_surveys.py --output outputs/hard_v3 --peer   # first, once
    python pipelines/bench_priors.py --hard outputs/hard_v3 --output outputs/priors

Writes ``OUT/summary.json`` and ``OUT/summary.md``; finished rows are reused.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("TQDM_MININTERVAL", "30")

from drkf_sfm.atomic import write_json, write_text  # noqa: E402
from drkf_sfm.sfm import reconstruct  # noqa: E402
from drkf_sfm.sim import pose_errors  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_hard_surveys import NEIGHBOURS  # noqa: E402

SURVEYS = ("baseline", "yaw-roll", "wide-lens", "crop-rows", "low-overlap", "gps-noise-drift",
           "wrong-gps", "all-at-once")
# name -> reconstruct settings; the default's std is database.DEFAULT_GPS_STD
VARIANTS = {"priors 5/20 m (default)": {},
            "priors 15/60 m": {"gps_std": (15.0, 60.0)},
            "no priors": {"use_priors": False}}
REUSED = ("features.h5", "matches.h5", "pairs.txt", "state.json")


def run_one(hard: Path, out: Path, survey: str, variant: str) -> dict:
    src = next((hard / survey).glob("recon-*"), None)
    if src is None or not (src / "matches.h5").is_file():
        raise SystemExit(f"{hard / survey}: no reconstruction to reuse; run bench_hard_surveys.py first")
    dst = out / survey / variant.split(" (")[0].replace(" ", "-").replace("/", "-")
    if not (dst / "report.json").is_file():
        dst.mkdir(parents=True, exist_ok=True)
        for name in REUSED:  # the features and matches are the hard bench's own: only mapping reruns
            if (src / name).is_file():
                shutil.copyfile(src / name, dst / name)
        state = json.loads((src / "state.json").read_text())
        reconstruct.run(hard / survey / "survey" / "images", dst, features=state["settings"]["features"],
                        device="cpu", num_neighbors=NEIGHBOURS, ortho=False, **VARIANTS[variant])
    report = json.loads((dst / "report.json").read_text())
    model = dst / "sparse" / "0"
    err = pose_errors(model, hard / survey / "survey" / "truth.json") if model.is_dir() else {}
    return {"survey": survey, "variant": variant, "registered": report.get("registered", 0),
            "images": report.get("images"), "verdict": (report.get("verdict") or {}).get("verdict"),
            "position_median_m": (err.get("position_m") or {}).get("median"),
            "reprojection_error_px": report.get("mean_reprojection_error_px"),
            "map_s": (report.get("timings_s") or {}).get("map")}


def markdown(rows: list[dict], peer: dict) -> str:
    names = list(VARIANTS)
    head = "| survey | " + " | ".join(names) + " | pycolmap SIFT |\n|---|" + "---|" * (len(names) + 1) + "\n"
    body = ""
    for survey in dict.fromkeys(r["survey"] for r in rows):
        cells = []
        for name in names:
            r = next((r for r in rows if r["survey"] == survey and r["variant"] == name), None)
            m = r and r["position_median_m"]
            cells.append("" if r is None else (f"{m:.3f} m ({r['registered']}/{r['images']})" if m is not None
                                               else f"no model ({r['verdict']})"))
        p = peer.get(survey)
        cells.append("" if p is None else f"{p:.3f} m")
        body += f"| {survey} | " + " | ".join(cells) + " |\n"
    return head + body


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--hard", type=Path, default=Path("outputs/hard_v3"), help="bench_hard_surveys.py's output")
    p.add_argument("--output", type=Path, default=Path("outputs/priors"))
    p.add_argument("--only", nargs="*", default=list(SURVEYS), choices=SURVEYS)
    args = p.parse_args()
    summary = args.hard / "summary.json"
    if not summary.is_file():
        sys.exit(f"{summary}: not found; run pipelines/bench_hard_surveys.py --output {args.hard} --peer first")
    peer = {r["survey"]: r.get("peer_position_median_m") for r in json.loads(summary.read_text())["rows"]}
    rows = []
    for survey in args.only:
        for variant in VARIANTS:
            rows.append(run_one(args.hard, args.output, survey, variant))
            print(json.dumps(rows[-1]), flush=True)
    write_json(args.output / "summary.json", {"rows": rows})
    write_text(args.output / "summary.md", markdown(rows, peer))
    print(markdown(rows, peer))


if __name__ == "__main__":
    main()
