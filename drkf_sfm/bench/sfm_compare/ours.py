"""The SfM benchmark's run of our pipeline (``drkf_sfm.sfm.reconstruct``), with GPS priors or
without them (then taking over the features, pairs and matches of the run with priors)."""

from __future__ import annotations

import shutil
import time
import traceback
from pathlib import Path
from typing import Any

from ...errors import UserError
from ...sfm import reconstruct, report
from ...sfm.database import DEFAULT_CAMERA_MODEL
from ...sfm.stages import STATE_FILE, Stages
from .common import BENCH_FILE, finished, log, read_json

# Stages that ours-no-priors takes over from ours (same photos, features and pairs).
SHARED_STAGES = ("extract", "pairs", "match")


def run_ours(image_dir: Path, folder: Path, features: str, use_priors: bool,
             num_neighbors: int, max_keypoints: int, resize_max: int, device: str,
             overwrite: bool, share_from: Path | None = None,
             matcher: str = "mutual-nn") -> dict[str, Any]:
    """Our pipeline into ``folder``; returns its bench record (resumed if finished).

    ``share_from``: a finished run of ours on the same photos and features whose features,
    pairs and matches are copied in first, so that only import and mapping run again.
    """
    from ...features.extractors import fingerprint_of

    # the fingerprint (weights digest) so that retrained weights are not "finished earlier"
    settings = {"pipeline": "ours", "features": features,
                "feature_fingerprint": fingerprint_of(features, max_keypoints),
                "use_priors": use_priors,
                "pairs": "gps", "num_neighbors": num_neighbors,
                "max_keypoints": max_keypoints, "resize_max": resize_max,
                "camera_model": DEFAULT_CAMERA_MODEL,
                **({"matcher": matcher} if matcher != "mutual-nn" else {})}
    done = None if overwrite else finished(folder, settings)
    if done:
        log(f"{folder.name}: finished earlier, reused ({done['wall_s']:.0f} s then)")
        return done
    log(f"{folder.name}: drkf_sfm reconstruct, features={features}, "
        f"priors={'on' if use_priors else 'off'}")
    if overwrite and share_from is not None:
        shutil.rmtree(folder, ignore_errors=True)
        overwrite = False   # the shared files are fresh; main(overwrite) would redo them
    folder.mkdir(parents=True, exist_ok=True)
    (folder / BENCH_FILE).unlink(missing_ok=True)
    shared = share_from is not None and _share(share_from, folder)
    t0 = time.perf_counter()
    error = None
    try:
        reconstruct.run(image_dir, folder, features=features, pairs="gps",
                         num_neighbors=num_neighbors, max_keypoints=max_keypoints,
                         resize_max=resize_max, device=device, use_priors=use_priors,
                         overwrite=overwrite, matcher=matcher)
    except Exception as e:  # noqa: BLE001 - a benchmark records a failure and goes on
        error = f"{type(e).__name__}: {e}"
        log(f"{folder.name}: FAILED: {error}")
        if not isinstance(e, UserError):
            traceback.print_exc()
    wall = time.perf_counter() - t0
    rep = read_json(folder / "report.json")
    timings = dict(rep.get("timings_s", {}))
    if shared:
        timings.update({k: f"from {share_from.name}" for k in SHARED_STAGES
                        if k in timings and not isinstance(timings[k], (int, float))})
    record = {"complete": error is None and bool(rep), "settings": settings,
              "wall_s": round(wall, 2), "timings_s": timings, "error": error,
              "shared_from": share_from.name if shared else None}
    report.write_json(folder / BENCH_FILE, record)
    log(f"{folder.name}: done in {wall:.0f} s")
    return record


def _share(src: Path, dst: Path) -> bool:
    """Copy a finished run's features, pairs and matches (and their state) into ``dst``.

    reconstruct's own resume (state.json digests of names, features and pairs) then skips
    those stages; import and map are forgotten so that they run with the new priors setting.
    """
    if not read_json(src / BENCH_FILE).get("complete"):
        return False
    files = ("features.h5", "pairs.txt", "matches.h5")
    if not all((src / f).is_file() for f in files) or (dst / "features.h5").exists():
        return False
    for f in files:
        shutil.copy2(src / f, dst / f)
    shutil.copy2(src / STATE_FILE, dst / STATE_FILE)
    Stages(dst).forget("import", "map")
    log(f"{dst.name}: features, pairs and matches copied from {src.name}")
    return True
