"""Matching stage: features.h5 + pairs.txt -> matches.h5 (hloc layout, see ``features.h5io``).

The matcher is a plug-in chosen by conf (``confs``; default ``mutual-nn``, mutual nearest
neighbours with optional ratio test and distance cap). The stage resumes: pairs already stored
(either order) are skipped; the crash-safety scheme is the one of ``h5io`` (one flushed,
done-marked group per pair). Each image's features are read and prepared once: pairs are
taken image by image, and an LRU cache keeps the images that later pairs revisit.

On the CPU, pairs are matched in parallel, one pair per core on one PyTorch thread each
(``executor.ThreadExecutor`` says why). Results are written by this thread in the pairs'
order, so the file is the same byte for byte whatever the number of workers.

Python API, as hloc's ``match_features.main``::

    from drkf_sfm.matching import match
    match.main("mutual-nn", "pairs.txt", "features.h5", "matches.h5")
    match.main({"model": {"name": "mutual-nn", "ratio": 0.9}}, pairs, features, matches)
"""

from __future__ import annotations

import json
import logging
import os
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import torch
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from .. import heap
from ..errors import UserError
from ..executor import local_executor, one_torch_thread, ordered, shards, worker_cached
from ..features import h5io
from ..features.extractors import resolve_device
from . import confs
from .matchers.base import BaseMatcher, Features
from .matchers.mutual_nn import mutual_nn  # noqa: F401  (the project's matcher, as before)
from .pairs import read_pairs

logger = logging.getLogger(__name__)

CACHE_IMAGES = 64  # prepared feature sets kept in memory; pairs lists revisit images in runs
MATCH_SHARD = 64   # pairs per cluster task (consecutive pairs share their first image)


def main(conf: str | Mapping[str, Any] | None, pairs: str | Path, features: str | Path,
         matches: str | Path | None = None, *, device: str = "auto", overwrite: bool = False,
         executor: Any = None, workers: int | None = None, **legacy: Any) -> Path:
    """Match every pair of ``pairs`` with the matcher of ``conf`` into ``matches``; returns it.

    ``conf`` is a conf name (``confs.conf_names()``), a conf dict (``{"model": {"name": ...,
    **settings}}``) or None (the default). Pairs whose images have no features (skipped at
    extraction) are left out with a warning. ``executor`` (``drkf_sfm.executor``): match on
    a cluster's workers; this process still writes the file, in the same order.
    ``workers``: pairs matched at once in this process (default: one per core on the CPU, one
    on a GPU, one for a matcher that is not ``thread_safe``).
    """
    if isinstance(conf, os.PathLike):  # the old signature: main(features, pairs, matches, ratio=...)
        warnings.warn("match.main(features, pairs, matches, ...) is deprecated; call "
                      "match.main(conf, pairs, features, matches)", DeprecationWarning, 2)
        features, matches = conf, features
        conf = confs.make_conf(confs.DEFAULT, ratio=legacy.pop("ratio", None),
                               max_distance=legacy.pop("max_distance", None))
    if legacy or matches is None:
        raise TypeError(f"match.main() needs (conf, pairs, features, matches), got unexpected "
                        f"arguments {sorted(legacy)}" if legacy else "match.main() needs matches")
    conf, matcher = confs.resolve(conf)
    feature_path, pairs_path, match_path = Path(features), Path(pairs), Path(matches)
    if not feature_path.is_file():
        raise UserError(f"features file {feature_path} does not exist")
    pair_list = read_pairs(pairs_path)
    dev = resolve_device(device)
    features_conf = h5io.read_conf(feature_path)
    conf, matcher = confs.bind_features(conf, matcher, features_conf)
    recorded = confs.file_conf(conf, matcher, features_conf)
    with h5io.open_input(feature_path) as ff, \
            h5io.open_output(match_path, "matches", recorded, overwrite) as mf:
        todo, total = _todo(pair_list, set(h5io.list_names(ff)), mf)
        if not todo:
            logger.info(f"all {total} pairs already in {match_path}")
            return match_path
        if executor is not None and executor.name != "local":
            results = ordered(executor, match_shard, shards(todo, MATCH_SHARD), conf,
                              str(feature_path), device)
            with logging_redirect_tqdm():
                for a, b, m0, s0, attrs in tqdm(results,
                                                total=len(todo), unit="pair",
                                                desc=f"match {matcher.name} ({executor.name})"):
                    h5io.write_matches(mf, a, b, m0, s0, attrs)
            return match_path
        cache = _FeatureCache(ff, matcher, dev)
        jobs = ([(a, b, cache.get(a), cache.get(b))] for a, b in todo)  # read here, in order
        with logging_redirect_tqdm(), local_executor(workers, matcher.thread_safe, dev) as ex, \
                tqdm(total=len(todo), desc=f"match {matcher.name}", unit="pair") as bar:
            for a, b, m0, s0, attrs in ordered(ex, _match_shard, jobs, matcher):
                h5io.write_matches(mf, a, b, m0, s0, attrs)
                bar.update(1)
    return match_path


def match_shard(pairs: list[tuple[str, str]], conf: dict, feature_path: str, device: str
                ) -> list[tuple[str, str, np.ndarray, np.ndarray, dict]]:
    """What a cluster worker runs (Dask and Ray pickle it by name): [(a, b, matches0,
    scores0, attrs)] for ``pairs``, as ``main`` computes them, with the worker's own matcher."""
    one_torch_thread(resolve_device(device).type == "cpu")
    key = "match" + json.dumps(conf, sort_keys=True, default=str) + device
    _, matcher = worker_cached(key, lambda: confs.resolve(conf))
    with h5io.open_input(feature_path) as ff:
        cache = _FeatureCache(ff, matcher, resolve_device(device))
        return _match_shard(((a, b, cache.get(a), cache.get(b)) for a, b in pairs), matcher)


def _match_shard(jobs: Iterable[tuple[str, str, Features, Features]], matcher: BaseMatcher
                 ) -> list[tuple[str, str, np.ndarray, np.ndarray, dict]]:
    return [(a, b, *_numpy(*matcher.match(f0, f1))) for a, b, f0, f1 in jobs]


def _numpy(m0: torch.Tensor, s0: torch.Tensor, attrs: dict | None = None
           ) -> tuple[np.ndarray, np.ndarray, dict]:
    """matches.h5's dtypes: matches0 int32, matching_scores0 float32; the pair's attributes."""
    return m0.cpu().numpy().astype(np.int32), s0.float().cpu().numpy(), dict(attrs or {})


def _todo(pair_list: list[tuple[str, str]], have: set[str], mf) -> tuple[list, int]:
    """The pairs still to match, each unordered pair once, grouped by their first image."""
    clash = h5io.key_collisions(n for p in pair_list for n in p)
    for n, other in clash.items():
        logger.warning(f"warning: skipping the pairs of {n}: its matches.h5 key is the one "
                       f"of {other} ('/' is stored as '-'); rename one of them")
    todo, seen, missing = [], set(), set()
    for a, b in pair_list:
        key = (a, b) if a <= b else (b, a)
        if a == b or key in seen or a in clash or b in clash:
            continue
        seen.add(key)
        if a not in have or b not in have:
            missing.update(n for n in (a, b) if n not in have)
            continue
        if not h5io.find_pair(mf, a, b):
            todo.append((a, b))
    if missing:
        logger.warning(f"warning: {len(missing)} image(s) of the pairs have no features "
                       f"(e.g. {sorted(missing)[0]}); their pairs are skipped")
    first = {}
    for a, _ in todo:
        first.setdefault(a, len(first))
    todo.sort(key=lambda p: first[p[0]])  # stable: the pairs file's order within an image
    return todo, len(seen)


class _FeatureCache:
    """Each image's ``required_inputs`` as tensors on the device, prepared by the matcher."""

    def __init__(self, f, matcher: BaseMatcher, device: torch.device,
                 size: int = CACHE_IMAGES):
        self.f, self.matcher, self.device, self.size = f, matcher, device, size
        self.items: OrderedDict[str, Features] = OrderedDict()
        self.trimmer = heap.Trimmer(size)  # evicted sets: their memory back to the system

    def get(self, name: str) -> Features:
        if name in self.items:
            self.items.move_to_end(name)
            return self.items[name]
        raw = h5io.read_features(self.f, name)
        feats = {}
        for key in self.matcher.required_inputs:
            if key not in raw:
                raise UserError(f"matcher {self.matcher.name!r} needs {key!r}, which the "
                                f"features of {name} lack")
            v = raw[key]
            if key == "descriptors":  # stored (D, N), hloc's layout; matchers take (N, D)
                v = np.ascontiguousarray(v.T)
            feats[key] = torch.from_numpy(np.asarray(v)).to(self.device)
        self.items[name] = feats = self.matcher.prepare(feats)
        if len(self.items) > self.size:
            self.items.popitem(last=False)
            self.trimmer.tick()
        return feats
