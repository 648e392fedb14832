"""The shard functions workers run: pure computation, arrays back, no file written.

They live at module level so that Dask and Ray pickle them by name; a worker keeps its
extractor / matcher between shards (built once per process, like the local run's).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from . import Executor, ordered, shards

EXTRACT_SHARD = 4    # images per task: a killed worker loses little
MATCH_SHARD = 64     # pairs per task (consecutive pairs share their first image)

_cache: dict[str, Any] = {}


def _one_torch_thread(device: str) -> None:
    """As the in-process ``ThreadExecutor``: one PyTorch thread per task on the CPU, so a
    worker computes the bits a local run does (and workers do not oversubscribe the cores)."""
    import torch

    from ..features.extractors import resolve_device

    if resolve_device(device).type == "cpu":
        torch.set_num_threads(1)


def _cached(kind: str, conf: Any, device: str, build) -> Any:
    key = kind + json.dumps(conf, sort_keys=True, default=str) + device
    if key not in _cache:
        _cache.clear()  # one model per worker process at a time
        _cache[key] = build()
    return _cache[key]


def extract_shard(names: list[str], model_conf: dict, image_dir: str, resize_max: int | None,
                  device: str) -> list[tuple[str, Any]]:
    """[(name, (pred, size, uncertainty) or the reason it is skipped)] for ``names``."""
    from ..features.extract import _compute_shard, _Lazy

    _one_torch_thread(device)
    extractor = _cached("extract", model_conf, device, lambda: _Lazy(model_conf, device))
    return _compute_shard(names, extractor, Path(image_dir), resize_max)


def match_shard(pairs: list[tuple[str, str]], conf: dict, feature_path: str,
                device: str) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """[(a, b, matches0 int32, scores0 float32)] for ``pairs``, as ``match.main`` computes."""
    from ..features import h5io
    from ..features.extractors import resolve_device
    from ..matching import confs
    from ..matching.match import _FeatureCache, _match_shard

    _one_torch_thread(device)
    _, matcher = _cached("match", conf, device, lambda: confs.resolve(conf))
    with h5io.open_input(feature_path) as ff:
        cache = _FeatureCache(ff, matcher, resolve_device(device))
        return _match_shard(((a, b, cache.get(a), cache.get(b)) for a, b in pairs), matcher)


def extract_results(executor: Executor, model_conf: dict, image_dir: Path, names: list[str],
                    resize_max: int | None, device: str) -> Iterator[tuple[str, Any]]:
    return ordered(executor, extract_shard, shards(names, EXTRACT_SHARD), model_conf,
                   str(image_dir), resize_max, device)


def match_results(executor: Executor, conf: dict, feature_path: Path,
                  pairs: list[tuple[str, str]], device: str) -> Iterator[tuple]:
    return ordered(executor, match_shard, shards(pairs, MATCH_SHARD), conf,
                   str(feature_path), device)
