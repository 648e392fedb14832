"""The homography benchmark stage: extract, match with mutual NN, score MMA, write results.

``evaluate(dataset_spec, splits, methods, output)`` is the one public entry; the CLI
(``drkf-sfm eval-homography``) and ``pipelines/bench_homography.py`` are thin calls into it.
Every method sees the same grayscale uint8 images, the same keypoint budget and the same
matcher (``drkf_sfm.matching.match.mutual_nn``), so differences come from the features alone.
"""

from __future__ import annotations

import logging
import platform
import re
from collections import Counter
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence as Seq

import numpy as np
import torch
from tqdm import tqdm

from ..atomic import write_json
from ..errors import UserError
from .feature_store import FeatureStore, store_folder
from .aerial_views import AerialConfig
from .homography import SPLITS, Sequence, load_split, parse_dataset
from .metrics import THRESHOLDS, MMAAccumulator, PairResult, match_errors, pair_accuracy, rotation_deg
from .tables import homography_table

log = logging.getLogger(__name__)

Extractor = Callable[[np.ndarray], dict]
Matcher = Callable[[torch.Tensor, torch.Tensor], tuple]
MethodSpec = str | tuple[str, Extractor]


def parse_splits(splits: str | Iterable[str]) -> list[str]:
    """``both`` / ``standard`` / ``rotated`` / a list of those -> list of split names."""
    if isinstance(splits, str):
        splits = [s.strip() for s in splits.split(",") if s.strip()]
    out: list[str] = []
    for s in splits:
        for name in (SPLITS if s == "both" else (s,)):
            if name not in SPLITS:
                raise UserError(f"unknown split {name!r}; choose from standard, rotated, both")
            if name not in out:
                out.append(name)
    if not out:
        raise UserError("no split given")
    return out


def default_matcher() -> Matcher:
    """The project's mutual nearest-neighbour matcher (the same one for every method)."""
    try:
        from ..matching.match import mutual_nn
    except ImportError as e:
        raise UserError(f"drkf_sfm.matching.match.mutual_nn is not available ({e})") from e
    return mutual_nn


# Every method the result tables (docs/results.md) report, in table order.
TABLE_METHODS = ("drkf", "rkf", "base", "mofa", "sift", "colmap-sift", "orb", "akaze",
                 "aliked-n16", "aliked-n16rot", "disk", "xfeat")


def available_methods(features: str | None) -> list[str]:
    """The comma-separated ``features`` (default: TABLE_METHODS) that can run here; the others
    are named in one notice line. Weights paths (``.pt``) always count as available."""
    from ..features.extractors import available_extractors

    available = available_extractors()
    wanted = features.split(",") if features else list(TABLE_METHODS)
    methods = [m for m in wanted if available.get(split_method(m)[0], m.endswith(".pt"))]
    missing = [m for m in wanted if m not in methods]
    if missing:
        print(f"not available here (skipped): {', '.join(missing)}")
    return methods


def resolve_methods(methods: Iterable[MethodSpec] | Mapping[str, Extractor], max_keypoints: int,
                    device: str) -> tuple[list[tuple[str, Extractor]], dict[str, str]]:
    """Named extractors (via ``get_extractor``) or ready (name, callable) pairs; optional peers
    that are not installed, and confs whose weights are not shipped, are skipped with a notice."""
    if isinstance(methods, Mapping):
        methods = list(methods.items())
    elif isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    resolved, skipped = [], {}
    for m in methods:
        if not isinstance(m, str):
            resolved.append((m[0], m[1]))
            continue
        from ..features import extractors  # imported here: a bench run with only callables needs no torch models

        try:
            features, _ = split_method(m)
            resolved.append((m, extractors.get_extractor(features, max_keypoints=max_keypoints, device=device)))
        except extractors.ExtractorUnavailable as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            print(f"skipping {m}: {msg}")
            skipped[m] = msg
    if not resolved:
        raise UserError("no method to evaluate" + (f" (skipped: {', '.join(skipped)})" if skipped else ""))
    return resolved, skipped


def match_pair(f0: dict, f1: dict, matcher: Matcher) -> tuple[np.ndarray, dict]:
    """``matches0`` (N0,) int64 with -1 for unmatched (none when a side is empty) and what the
    matcher reported of the pair (e.g. ``steer_power``)."""
    n0, n1 = len(f0["keypoints"]), len(f1["keypoints"])
    if n0 == 0 or n1 == 0:
        return np.full(n0, -1, dtype=np.int64), {}
    out = matcher(torch.from_numpy(f0["descriptors"]), torch.from_numpy(f1["descriptors"]))
    m0 = out[0].cpu().numpy() if isinstance(out[0], torch.Tensor) else np.asarray(out[0])
    return m0.astype(np.int64).reshape(-1), dict(out[2]) if len(out) > 2 else {}


def split_method(spec: str) -> tuple[str, str | None]:
    """``FEATURES+MATCHER`` -> (features, matcher conf); plain ``FEATURES`` -> (it, None)."""
    features, _, matcher = spec.partition("+")
    return features, matcher or None


def method_matcher(spec: str, default: Matcher) -> Matcher:
    """The matcher of a method spec: ``default`` unless it names a matcher conf after ``+``
    (with ``@key=value`` settings, see ``matching.confs.parse_name``); a steered conf takes the
    features' shipped steerer."""
    features, conf = split_method(spec)
    if conf is None:
        return default
    from ..matching import confs as match_confs

    full, matcher = match_confs.resolve(conf)
    full, matcher = match_confs.bind_features(full, matcher, {"model": {"name": features}})
    return matcher


def evaluate(dataset_spec: str, splits: str | Iterable[str] = "both",
             methods: Iterable[MethodSpec] | Mapping[str, Extractor] = ("sift",),
             output: str | Path = "outputs/bench_homography", max_keypoints: int = 4096,
             max_images: int | None = None, seed: int = 0, work_size: int = 800,
             cache_dir: str | Path | None = None, device: str = "auto",
             matcher: Matcher | None = None, thresholds: Seq[int] = THRESHOLDS,
             progress: bool = True, plot: bool = True) -> dict:
    """Run the homography benchmark; writes ``results.json`` (and ``mma.png``) under ``output``.

    Args:
        dataset_spec: ``aerial[:DIR]`` or ``hpatches:DIR``.
        splits: ``standard``, ``rotated``, ``both`` or a list.
        methods: extractor names for ``get_extractor``, or (name, callable) pairs whose callable
            maps a gray uint8 (H, W) image to numpy ``keypoints`` (N, 2) and ``descriptors`` (N, D).
        max_images: aerial source images / HPatches sequences to use (first N, sorted); None = all.
        work_size: long side (px) of the aerial reference images; HPatches stays native.
        cache_dir: where generated aerial views live; default ``<output>/cache``. Features
            of methods with a ``fingerprint`` (every named extractor) are kept there too, under
            ``features/FINGERPRINT/``, keyed by the image's content (``feature_store``): a
            rerun, or a run that adds methods, extracts only what it has not seen (times per
            image are those measured when the features were computed).
    Returns:
        The dict written to ``results.json``.
    """
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    kind, _ = parse_dataset(dataset_spec)
    split_names = parse_splits(splits)
    thresholds = tuple(int(t) for t in thresholds)
    cfg = AerialConfig(work_size=work_size)
    cache_dir = Path(cache_dir) if cache_dir else output / "cache"
    matcher = matcher or default_matcher()

    datasets: dict[str, list[Sequence]] = {}
    split_info: dict[str, dict] = {}
    for split in split_names:
        sequences, manifest = load_split(dataset_spec, split, cache_dir, seed, max_images, cfg)
        if kind == "hpatches" and split == "rotated":
            mpath = output / "rotated_manifest.json"
            write_json(mpath, manifest)
        else:
            mpath = Path(manifest["cache_dir"]) / "manifest.json" if kind == "aerial" else None
        datasets[split] = sequences
        split_info[split] = {
            "n_sequences": len(sequences), "n_pairs": sum(s.n_pairs for s in sequences),
            "manifest": str(mpath) if mpath else None,
            "settings": {"seed": seed, "rotation": "uniform [0, 360) deg, expanded canvas" if split == "rotated"
                         else ("within +-%g deg" % cfg.standard_max_angle if kind == "aerial" else "none"),
                         **({"work_size": work_size, "generator": cfg.to_dict()} if kind == "aerial" else
                            {"resolution": "native", "excluded": manifest.get("excluded", [])})},
            "methods": {},
        }
    # images used by several pairs (the references, shared by both splits) are extracted once
    uses = Counter(v.key for seqs in datasets.values() for s in seqs for v in [s.reference] * s.n_pairs + s.targets)

    resolved, skipped = resolve_methods(methods, max_keypoints, device)
    results = {
        "dataset": dataset_spec, "kind": kind, "splits": split_info, "skipped": skipped,
        "settings": {"max_keypoints": max_keypoints, "max_images": max_images, "seed": seed,
                     "thresholds": list(thresholds), "matcher": "mutual_nn (drkf_sfm.matching.match)",
                     "image": "grayscale uint8", "work_size": work_size if kind == "aerial" else None,
                     "torch_threads": torch.get_num_threads(), "machine": platform.machine()},
    }
    total_pairs = sum(info["n_pairs"] for info in split_info.values())
    for name, extractor in resolved:
        pair_matcher = method_matcher(name, matcher)
        fingerprint = getattr(extractor, "fingerprint", None)
        store = FeatureStore(extractor, store_folder(cache_dir / "features", fingerprint)
                             if fingerprint else None)

        def features(key: str, load: Callable[[], np.ndarray]) -> dict:
            # images used by several pairs stay in memory
            return store.get(key, load, remember=uses[key] > 1)

        bar = tqdm(total=total_pairs, desc=f"{name:>14s}", unit="pair", disable=not progress, leave=True)
        for split, sequences in datasets.items():
            acc = MMAAccumulator(thresholds)
            store.times.clear()  # per split; references cached from an earlier split cost nothing here
            for seq in sequences:
                f0 = features(seq.reference.key, seq.reference.load)
                for k, view in enumerate(seq.targets):
                    holder = {}

                    def load_target(k=k) -> np.ndarray:
                        holder["img"], holder["H"] = seq.target(k)
                        return holder["img"]

                    f1 = features(view.key, load_target)
                    H = holder["H"] if "H" in holder else seq.target(k)[1]
                    m0, info = match_pair(f0, f1, pair_matcher)
                    errors = match_errors(f0["keypoints"], f1["keypoints"], m0, H)
                    acc.add(PairResult(seq.name, str(k + 2), seq.group, pair_accuracy(errors, thresholds),
                                       (len(f0["keypoints"]), len(f1["keypoints"])), int((m0 >= 0).sum()),
                                       # at the keypoints' centroid: about the image centre
                                       rotation_deg(H, tuple(np.mean(f0["keypoints"], 0)))
                                       if len(f0["keypoints"]) else None,
                                       info),
                            keys=(seq.reference.key, view.key))
                    bar.update(1)
            entry = acc.summary()
            times = store.times
            entry["time_per_image_s"] = round(float(np.mean(times)), 4) if times else None
            groups = acc.summary_by_group()
            if groups:
                entry["groups"] = groups
            entry["rotation_bins"] = acc.summary_by_rotation()
            split_info[split]["methods"][name] = entry
            safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(name).stem if name.endswith(".pt") else name)
            write_json(output / f"pairs-{split}-{safe}.json", [p.to_dict() for p in acc.pairs], indent=None)
        bar.close()
        # written after every method, so a long run that is stopped keeps what it finished
        write_json(output / "results.json", results)
    if plot:
        from .plots import plot_mma
        plot_mma(results, output / "mma.png")
    return results


markdown_table = homography_table  # its name before tables.py held it
