"""``evaluate`` (``drkf-sfm bev-eval``): relative-pose mAA of feature methods on a BEV folder.

For every pair of ``bev.json``: the method's features of both pictures (cached per picture),
the mutual-NN matches, the relative pose by essential-matrix RANSAC with the ground-truth K
(``bench.pose``), its rotation and translation errors, and the match precision against the
sparse depth (``geometry.reprojection_errors``). Scores the pose mAA overall, per rotation bin
and per source (real / synthetic). Per-pair records are cached too (``PairCache``), so a stopped
evaluation resumes and builds that share pairs score them once.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ...atomic import write_json
from ...errors import UserError
from ...executor import ThreadExecutor, cpu_count, ordered
from .. import pose
from ..feature_store import FeatureStore, file_digest, file_key, safe_name, store_folder
from .geometry import CORRECT_PX, DEPTH_RADIUS_PX, load_depth, reprojection_errors
from .plots import draw_matches, plot_curves
from .sampling import bin_index, bin_label, num_bins
from .schema import BEV_JSON, load_bev

RESULTS_JSON = "results.json"
PAIR_CACHE = "pairs.jsonl"  # per-pair records, in the method's feature-store folder


class FeatureCache:
    """Features of one method for the pictures of a BEV folder (``root``), in the shared
    ``FeatureStore`` at ``folder``.

    Files are keyed by image name and a digest of the picture's bytes (``file_key``), so one
    store can serve several BEV builds (the rolled build shares its real pictures with the
    default one) and two surveys with the same file names never mix.
    """

    def __init__(self, extractor: Callable[[np.ndarray], dict], folder: Path, root: Path,
                 keep: int = 32):
        # image0s recur in runs of pairs: keep a few in memory
        self.store = FeatureStore(extractor, folder, keep=keep)
        self.root = root
        self.digests: dict[str, str] = {}

    @property
    def times(self) -> list[float]:
        """Seconds of the extractions this cache ran (pictures found on disk not counted)."""
        return self.store.measured

    def key(self, name: str, file: str) -> str:
        """Cache key of a picture: its name and content digest."""
        if name not in self.digests:
            self.digests[name] = file_key(name, self.root / file)
        return self.digests[name]

    def __call__(self, name: str, file: str) -> dict[str, np.ndarray]:
        def load() -> np.ndarray:
            from ...features.images import read_image
            return read_image(self.root / file)

        return self.store.get(name, load, key=self.key(name, file))



def read_pair_cache(path: Path) -> dict[str, dict[str, Any]]:
    """Key -> per-pair record of a ``pairs.jsonl`` (``PairCache``); a cut line is skipped."""
    records: dict[str, dict[str, Any]] = {}
    for line in Path(path).read_text().splitlines():
        try:
            entry = json.loads(line)
            records[entry["key"]] = entry["record"]
        except (ValueError, KeyError, TypeError):
            continue  # a line cut short by an interruption
    return records


def cached_records(folder: str | Path) -> dict[str, dict[str, Any]]:
    """The per-pair records a method's cache folder holds (``--cache-dir``/FINGERPRINT)."""
    path = Path(folder) / PAIR_CACHE
    if not path.exists():
        raise UserError(f"{path} does not exist")
    return read_pair_cache(path)


def method_records(folders: Sequence[str | Path], methods: Sequence[str] | None = None
                   ) -> dict[str, list[dict[str, Any]]]:
    """Method -> per-pair records (``pairs-METHOD.json``) from bev-eval output folders.

    A method found in several folders is taken from the first. ``methods`` picks and orders
    them (each must be found); default every method found, sorted by name.
    """
    found: dict[str, list[dict[str, Any]]] = {}
    for folder in folders:
        for path in sorted(Path(folder).glob("pairs-*.json")):
            name = path.stem[len("pairs-"):]
            if name not in found:
                found[name] = json.loads(path.read_text())
    names = list(methods) if methods else sorted(found)
    # a method spec is found under its file-safe name (FEATURES+MATCHER -> FEATURES_MATCHER)
    missing = [n for n in names if n not in found and safe_name(n) not in found]
    if missing:
        raise UserError(f"no pairs-{safe_name(missing[0])}.json in {', '.join(map(str, folders))}")
    return {n: found[n] if n in found else found[safe_name(n)] for n in names}


class PairCache:
    """Per-pair records of one method, appended to ``folder/pairs.jsonl`` as they are scored.

    A stopped evaluation resumes where it was, and a pair seen in another build (the real
    pairs of a ``--synthetic-roll`` build are those of the default one) is not scored again.
    The key covers what the record depends on: both pictures' feature keys, both cameras, the
    depth map of the first and the evaluation settings.
    """

    def __init__(self, folder: Path, settings: Mapping[str, Any]):
        self.path = folder / PAIR_CACHE
        self.settings = json.dumps(settings, sort_keys=True)
        self.records = read_pair_cache(self.path) if self.path.is_file() else {}
        folder.mkdir(parents=True, exist_ok=True)

    def key(self, feat0: str, feat1: str, cam0: Mapping[str, Any], cam1: Mapping[str, Any],
            depth0: str | None) -> str:
        cams = [{k: cam[k] for k in ("K", "R", "t")} for cam in (cam0, cam1)]
        blob = json.dumps([feat0, feat1, cams, depth0, self.settings], sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()

    def get(self, key: str) -> dict[str, Any] | None:
        return self.records.get(key)

    def put(self, key: str, record: Mapping[str, Any]) -> None:
        self.records[key] = dict(record)
        with open(self.path, "a") as f:
            f.write(json.dumps({"key": key, "record": record}) + "\n")


def _read_results(path: Path, bev_digest: str, announce: bool = False) -> dict[str, Any]:
    """The methods of ``path`` that were scored on the bev.json whose digest is ``bev_digest``."""
    try:
        results: dict[str, Any] = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    stale = [m for m, e in results.items() if e.get("bev_sha1") != bev_digest]
    if stale and announce:
        print(f"dropping results of {', '.join(stale)} from {path}: made on another bev.json")
    return {m: e for m, e in results.items() if m not in stale}


def _finite(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 6)


def summarize(records: Sequence[Mapping[str, Any]], bin_deg: float,
              thresholds_deg: Sequence[float] = pose.THRESHOLDS_DEG,
              thresholds_m: Sequence[float] = pose.THRESHOLDS_M) -> dict[str, Any]:
    """mAA overall, per bin and per source (real / synthetic) of per-pair records.

    A record has ``err_rot`` / ``err_trans`` (None = failed = inf), ``rotation_deg``,
    ``synthetic``, ``n_matches``, ``n_inliers``.
    """
    def errs(rs):
        f = lambda v: float("inf") if v is None else float(v)  # noqa: E731
        return [f(r["err_rot"]) for r in rs], [f(r["err_trans"]) for r in rs]

    er, et = errs(records)
    out: dict[str, Any] = pose.pose_maa(er, et, thresholds_deg, thresholds_m)
    curves = pose.pose_accuracy(er, et, thresholds_deg, thresholds_m)
    out["curves"] = {k: [round(float(v), 6) for v in c] for k, c in curves.items()}
    out["thresholds_deg"] = list(thresholds_deg)
    out["thresholds_m"] = list(thresholds_m)
    out["failed"] = sum(r["err_rot"] is None for r in records)
    out["mean_matches"] = float(np.mean([r["n_matches"] for r in records])) if records else 0.0
    out["mean_inliers"] = float(np.mean([r["n_inliers"] for r in records])) if records else 0.0
    prec = [r["match_precision"] for r in records if r.get("match_precision") is not None]
    out["mean_match_precision"] = float(np.mean(prec)) if prec else None
    per_bin = {}
    for k in range(num_bins(bin_deg)):
        rs = [r for r in records if bin_index(r["rotation_deg"], bin_deg) == k]
        if rs:
            per_bin[bin_label(k, bin_deg)] = pose.pose_maa(*errs(rs), thresholds_deg, thresholds_m)
    out["per_bin"] = per_bin
    by_source = {}
    for key, flag in (("real", False), ("synthetic", True)):
        rs = [r for r in records if bool(r["synthetic"]) == flag]
        if rs:
            by_source[key] = pose.pose_maa(*errs(rs), thresholds_deg, thresholds_m)
    out["by_source"] = by_source
    return out


def matched_keypoints(f0: Mapping[str, np.ndarray], f1: Mapping[str, np.ndarray], m0: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) float64 keypoints of image 0 and image 1 for the matches ``m0`` (-1 = none)."""
    valid = np.flatnonzero(m0 >= 0)
    return (f0["keypoints"][valid].astype(np.float64),
            f1["keypoints"][m0[valid]].astype(np.float64))


def match_reprojection(kp0: np.ndarray, kp1: np.ndarray, depth0: np.ndarray | None,
                       cam0: Mapping[str, Any], cam1: Mapping[str, Any]) -> np.ndarray:
    """``reprojection_errors`` of matched keypoints, all NaN when image 0 has no depth map."""
    if depth0 is None:
        return np.full(len(kp0), np.nan)
    return reprojection_errors(kp0, kp1, depth0, cam0, cam1)


def evaluate_pair(f0: Mapping[str, np.ndarray], f1: Mapping[str, np.ndarray], m0: np.ndarray,
                  cam0: Mapping[str, Any], cam1: Mapping[str, Any], size0: tuple[int, int],
                  size1: tuple[int, int], depth0: np.ndarray | None = None
                  ) -> tuple[dict[str, Any], np.ndarray]:
    """Pose errors of one matched pair, and the per-match reprojection errors (NaN = no depth)."""
    kp0, kp1 = matched_keypoints(f0, f1, m0)
    R_gt, t_gt = pose.relative_pose(cam0["R"], cam0["t"], cam1["R"], cam1["t"])
    est = pose.estimate_relative_pose(kp0, kp1, np.asarray(cam0["K"]), np.asarray(cam1["K"]),
                                      size0, size1)
    e_rot, e_trans = pose.pose_errors(R_gt, t_gt, est)
    reproj = match_reprojection(kp0, kp1, depth0, cam0, cam1)
    checked = np.isfinite(reproj)
    rec = {"n_keypoints": [len(f0["keypoints"]), len(f1["keypoints"])],
           "n_matches": int(len(kp0)),
           "n_inliers": int(est.inliers.sum()) if est is not None else 0,
           "err_rot": _finite(e_rot), "err_trans": _finite(e_trans),
           "n_depth_checked": int(checked.sum()),
           "match_precision": (round(float((reproj[checked] <= CORRECT_PX).mean()), 6)
                               if checked.any() else None)}
    return rec, reproj




def picture_pairs(pairs: Sequence[Mapping[str, Any]], count: int = 4) -> list[int]:
    """Indices of up to ``count`` pairs whose angles are closest to 0, 360/count, ... degrees."""
    picked: list[int] = []
    for k in range(count):
        target = k * 360.0 / max(count, 1)
        def gap(i: int) -> tuple[float, int]:
            d = abs(pairs[i]["rotation_deg"] - target)
            return min(d, 360 - d), i

        order = sorted(range(len(pairs)), key=gap)
        for i in order:
            if i not in picked:
                picked.append(i)
                break
    return picked




def _each(shard: Sequence[int], fn: Callable) -> list:
    return [fn(i) for i in shard]


def evaluate(bev: str | Path, methods: Any = ("sift",), output: str | Path = "outputs/bev_eval",
             max_keypoints: int = 4096, device: str = "auto", max_pairs: int | None = None,
             num_pictures: int = 4, matcher: Callable | None = None, progress: bool = True,
             plot: bool = True, cache_dir: str | Path | None = None,
             workers: int | None = None) -> dict[str, Any]:
    """Score relative pose on the pairs of ``bev`` (folder or bev.json) for each method.

    ``methods``: comma-separated names / a list for ``get_extractor``, or (name, callable)
    pairs. Unavailable optional methods are skipped with a one-line notice. Writes
    ``results.json`` ({METHOD: summary}; merged with earlier methods in the same folder),
    ``pairs-METHOD.json``, ``curves.png`` and ``matches/METHOD/*.jpg``; returns the results.
    Features and per-pair records are cached under ``cache_dir`` (default ``output/cache``),
    so an interrupted run resumes and builds that share pictures share the work. ``workers``:
    pairs scored at once, each on one PyTorch thread (default one per core); the results do
    not depend on it.
    """
    from tqdm import tqdm

    from ..evaluate import default_matcher, match_pair, method_matcher, resolve_methods, split_method

    workers = cpu_count() if workers is None else workers
    if workers < 1:
        raise UserError(f"--workers must be at least 1, not {workers}")
    bev_path = Path(bev)
    root = bev_path if bev_path.is_dir() else bev_path.parent
    data = load_bev(bev_path)
    pairs = data["pairs"][:max_pairs] if max_pairs else data["pairs"]
    if not pairs:
        raise UserError(f"{root / BEV_JSON} has no pairs")
    bin_deg = float(data["meta"]["options"]["bin_deg"])
    images = data["images"]
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    matcher = matcher or default_matcher()
    resolved, skipped = resolve_methods(methods, max_keypoints, device)
    bev_digest = hashlib.sha1((root / BEV_JSON).read_bytes()).hexdigest()[:12]
    results_path = output / RESULTS_JSON
    results = _read_results(results_path, bev_digest, announce=True)
    pictures = set(picture_pairs(pairs, num_pictures))
    sizes: dict[str, tuple[int, int]] = {}
    cache_root = Path(cache_dir) if cache_dir is not None else output / "cache"
    settings = {"max_keypoints": max_keypoints, "matcher": "mutual_nn",
                "ransac": "pycolmap.estimate_essential_matrix, "
                          f"{pose.RANSAC_MAX_ERROR_PX} px, seed {pose.RANSAC_SEED}",
                "correct_px": CORRECT_PX, "depth_radius_px": DEPTH_RADIUS_PX}
    # a custom matcher gives other records: keep them apart from the default's
    record_settings = {**settings, "matcher_fn": getattr(matcher, "__qualname__", repr(matcher)),
                       "min_matches": pose.MIN_MATCHES}

    def size_of(name: str) -> tuple[int, int]:
        if name not in sizes:
            from PIL import Image  # reads the header only
            with Image.open(root / images[name]["file"]) as im:
                sizes[name] = im.size
        return sizes[name]

    for name, extractor in resolved:
        # keyed by what the extractor computes: a retrained model gets a fresh cache
        fingerprint = getattr(extractor, "fingerprint", f"{name}-n{max_keypoints}")
        folder = store_folder(cache_root, fingerprint)
        cache = FeatureCache(extractor, folder, root)
        pair_matcher = method_matcher(name, matcher)
        conf = split_method(name)[1]
        scored = PairCache(folder, {**record_settings, "matcher_conf": conf} if conf else record_settings)

        def score(i: int) -> tuple[int, str, dict[str, Any], bool, tuple | None]:
            """(index, key, record, newly scored, what a match picture needs) of pair ``i``;
            runs in a worker thread: the caller writes the records in pair order."""
            p = pairs[i]
            c0, c1 = images[p["image0"]], images[p["image1"]]
            depth_file = root / c0["depth"] if c0.get("depth") else None
            key = scored.key(cache.key(p["image0"], c0["file"]), cache.key(p["image1"], c1["file"]),
                             c0, c1, file_digest(depth_file) if depth_file else None)
            rec = scored.get(key)
            picture = plot and i in pictures
            if rec is not None and not picture:
                return i, key, rec, False, None
            f0, f1 = cache(p["image0"], c0["file"]), cache(p["image1"], c1["file"])
            m0, info = match_pair(f0, f1, pair_matcher)
            depth0 = load_depth(depth_file) if depth_file else None
            new = rec is None
            if new:
                rec, reproj = evaluate_pair(f0, f1, m0, c0, c1, size_of(p["image0"]),
                                            size_of(p["image1"]), depth0)
                rec = {**rec, **info}
            elif picture:
                reproj = match_reprojection(*matched_keypoints(f0, f1, m0), depth0, c0, c1)
            return i, key, rec, new, (f0, f1, m0, reproj) if picture else None

        records, reused = [], 0
        bar = tqdm(total=len(pairs), desc=f"{name:>12s}", unit="pair", disable=not progress)
        # pairs run in parallel threads (RANSAC and PyTorch release the GIL; the RANSAC seed
        # is fixed per pair), so the records do not depend on the number of workers
        with ThreadExecutor(workers) as executor:
            for i, key, rec, new, drawn in ordered(executor, _each, ([i] for i in range(len(pairs))), score):
                p = pairs[i]
                if new:
                    scored.put(key, rec)
                else:
                    reused += 1
                rec = {"image0": p["image0"], "image1": p["image1"],
                       "rotation_deg": p["rotation_deg"], "distance_m": p["distance_m"],
                       "synthetic": p["synthetic"], **rec}
                records.append(rec)
                bar.update()
                if drawn is not None:
                    from ...features.images import read_image
                    f0, f1, m0, reproj = drawn
                    c0, c1 = images[p["image0"]], images[p["image1"]]
                    err = (f"{rec['err_rot']:.2f} deg" if rec["err_rot"] is not None else "failed")
                    draw_matches(read_image(root / c0["file"]), read_image(root / c1["file"]),
                                 *matched_keypoints(f0, f1, m0), reproj,
                                 output / "matches" / safe_name(name)
                                 / f"{i:04d}_{p['rotation_deg']:05.1f}deg.jpg",
                                 f"{name}: {p['rotation_deg']:.1f} deg, {rec['n_matches']} matches, "
                                 f"rotation error {err}")
        bar.close()
        entry = summarize(records, bin_deg)
        entry.update({
            "time_per_image_s": round(float(np.mean(cache.times)), 4) if cache.times else None,
            "bev": str(root / BEV_JSON), "bev_sha1": bev_digest, "features": fingerprint,
            "settings": {**settings, "max_pairs": max_pairs},
            "pairs_reused_from_cache": reused,
        })
        write_json(output / f"pairs-{safe_name(name)}.json", records, indent=0)
        # after every method, so a long run that is stopped keeps what it finished; read again
        # first, so another bev-eval writing into the same folder meanwhile keeps its methods
        results = _read_results(results_path, bev_digest)
        results[name] = entry
        write_json(results_path, results)
    if skipped:
        write_json(output / "skipped.json", skipped)
    if plot and results:
        plot_curves(results, output / "curves.png")
    return results

