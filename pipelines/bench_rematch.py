"""What the guided rematch gains inside the gps-seeded mapper, against a simulated survey's truth.

Maps the database of a finished ``reconstruct`` output folder twice with the gps-seeded mapper
(``drkf_sfm.sfm.gps_seeded.run``, focal held as the mapper holds it), without and with the
guided rematch of weak overlapping pairs (``drkf_sfm.sfm.rematch``), and scores both models
against the simulator's ``truth.json``::

    python pipelines/bench_rematch.py outputs/hard_surveys/groups-every-heading/recon-sift-auto \\
        outputs/hard_surveys/groups-every-heading/survey

Writes ``RECON/bench_rematch.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from drkf_sfm.atomic import write_json
from drkf_sfm.sfm import gps_seeded, rematch
from drkf_sfm.sim import pose_errors


def run(recon: Path, survey: Path, use_guide: bool) -> dict:
    settings = json.loads((recon / "report.json").read_text())["settings"]
    guide = rematch.guide_for(settings["matcher"], recon / "features.h5") if use_guide else None
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "database.db"
        shutil.copyfile(recon / "database.db", db)
        notes: dict = {}
        t0 = time.perf_counter()
        models = gps_seeded.run(db, survey / "images", Path(tmp) / "work", refine_focal=False,
                                notes=notes, guide=guide)
        seconds = time.perf_counter() - t0
    row = {"guided": use_guide, "seconds": round(seconds, 1), **{
        k: notes.get("gps_seeded", {}).get(k) for k in ("placed", "pairs", "pairs_contradicting",
                                                        "rematch")}}
    if not models:
        return {**row, "registered": 0}
    rec = models[0]
    err = pose_errors(rec, survey / "truth.json")
    return {**row, "registered": rec.num_reg_images(), "points": rec.num_points3D(),
            "reprojection_px": round(rec.compute_mean_reprojection_error(), 3),
            "position_median_m": round(err["position_m"]["median"], 3),
            "position_max_m": round(err["position_m"]["max"], 3),
            "rotation_median_deg": round(err["rotation_deg"]["median"], 3)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recon", type=Path, help="a reconstruct output folder (database.db, features.h5)")
    p.add_argument("survey", type=Path, help="the simulated survey (images/, truth.json)")
    args = p.parse_args()
    for need in (args.recon / "database.db", args.recon / "features.h5", args.recon / "report.json",
                 args.survey / "truth.json"):
        if not need.is_file():
            p.error(f"{need} not found")
    rows = [run(args.recon, args.survey, g) for g in (False, True)]
    write_json(args.recon / "bench_rematch.json", {"rows": rows})
    print("| rematch | registered | points | reproj. px | position median / max (m) | rotation median (deg) | pairs rematched / improved (inliers before -> after) | s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        m = r.get("rematch") or {}
        found = f"{m.get('tried', 0)} / {m.get('improved', 0)} ({m.get('inliers_before', 0)} -> " \
                f"{m.get('inliers_after', 0)})" if r["guided"] else "-"
        print(f"| {'yes' if r['guided'] else 'no'} | {r['registered']} | {r.get('points', '-')} | "
              f"{r.get('reprojection_px', '-')} | {r.get('position_median_m', '-')} / "
              f"{r.get('position_max_m', '-')} | {r.get('rotation_median_deg', '-')} | {found} | "
              f"{r['seconds']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
