"""The benchmarks' feature store: each picture's features of one extractor, computed once.

The homography benchmark (``bench.evaluate``) and the BEV evaluation (``bench.bev.evaluate``)
share it. A store is one folder per extractor fingerprint (``Extractor.fingerprint``: name,
keypoint budget, weights digest or library version, non-default settings), so a retrained
model or an upgraded library never reuses stale files. In it, one file per picture::

    FOLDER/KEY.npz   keypoints    (N, 2) float32
                     descriptors  (N, D) float32
                     seconds      () float64, the extraction time when it was computed
                                  (absent from files that bev-eval wrote before the store
                                  was shared; such files still read)

``KEY`` names the picture's content: ``content_key`` (digest of the decoded gray pixels and the
size, for the homography benchmark's generated views, which have no file of their own) or
``file_key`` (the picture's name and a digest of its file's bytes, for a BEV picture: found
without decoding it). Files are written through ``atomic.atomic_path``: a killed run leaves only
whole files, and two runs sharing a store that extract one picture at once both end with a
whole file.

Not ``features/h5io.py``: one HDF5 file per store could not be written by two processes at once
(benchmark runs share a cache folder) and a killed writer can leave it unreadable; one small
file per picture needs neither a lock nor a repair.
"""

from __future__ import annotations

import hashlib
import re
import threading
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from ..atomic import atomic_path

Features = dict[str, np.ndarray]


def safe_name(name: str) -> str:
    """``name`` as one file or folder name: every character but letters, digits, ``-_.`` -> ``_``."""
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)


def store_folder(root: str | Path, fingerprint: str) -> Path:
    """The store of the extractor with ``fingerprint`` under ``root``.

    The homography benchmark used to collapse each run of other characters into one ``_``; its
    folder of that name is used when it exists and the new one does not, so its caches still
    read. The two names differ only for fingerprints with such runs.
    """
    root = Path(root)
    folder = root / safe_name(fingerprint)
    legacy = root / re.sub(r"[^A-Za-z0-9_.-]+", "_", fingerprint)
    if legacy != folder and legacy.is_dir() and not folder.is_dir():
        return legacy
    return folder


def file_digest(path: str | Path) -> str:
    """First 12 hex digits of the SHA-1 of a file's bytes."""
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()[:12]


def file_key(name: str, path: str | Path) -> str:
    """Store key of a picture file: its name (made safe) and the digest of its bytes, so one
    store serves several BEV builds that share pictures, and two surveys with the same file
    names never mix."""
    return f"{safe_name(name)}-{file_digest(path)}"


def content_key(image: np.ndarray) -> str:
    """Store key of a decoded picture: digest of its pixels, then ``WIDTHxHEIGHT``."""
    digest = hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest()[:16]
    return f"{digest}-{image.shape[1]}x{image.shape[0]}"


def as_features(out: Mapping[str, Any]) -> Features:
    """An extractor's output as float32 ``keypoints`` (N, 2) and ``descriptors`` (N, D)."""
    kp = np.asarray(out["keypoints"], dtype=np.float32).reshape(-1, 2)
    desc = np.asarray(out["descriptors"], dtype=np.float32)
    desc = desc.reshape(len(kp), -1) if len(kp) else desc.reshape(0, desc.shape[-1] if desc.ndim == 2 else 1)
    return {"keypoints": kp, "descriptors": desc}


def read_features(path: str | Path) -> tuple[Features, float | None]:
    """Features and the recorded extraction seconds (None if not recorded) of a store file."""
    with np.load(path) as z:
        feats = {"keypoints": z["keypoints"], "descriptors": z["descriptors"]}
        seconds = float(z["seconds"]) if "seconds" in z.files else None
    return feats, seconds


def write_features(path: str | Path, feats: Mapping[str, np.ndarray], seconds: float) -> None:
    """Write one store file atomically (the temp name is per process)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, ".npz") as tmp:
        np.savez(tmp, seconds=seconds, **feats)


class FeatureStore:
    """Features of one extractor, from memory, from ``folder`` or computed (then saved).

    ``folder`` None keeps nothing on disk (an extractor without a fingerprint). ``keep`` bounds
    the pictures held in memory (oldest dropped first; None = no bound). ``times`` lists the
    extraction seconds of every picture not served from memory (measured now, or as recorded
    in its file); ``measured`` only those extracted by this store.
    """

    def __init__(self, extractor: Callable[[np.ndarray], Mapping[str, Any]],
                 folder: str | Path | None, keep: int | None = None):
        self.extractor = extractor
        self.folder = Path(folder) if folder is not None else None
        self.keep = keep
        self.memory: dict[str, Features] = {}
        self.times: list[float] = []
        self.measured: list[float] = []
        # ``get`` may be called from several threads: one picture is extracted once, and an
        # extractor that is not thread-safe runs in one thread at a time
        self._lock = threading.Lock()
        self._picture_locks: dict[str, threading.Lock] = {}
        self._extract_lock = (nullcontext() if getattr(extractor, "thread_safe", False)
                              else threading.Lock())

    def get(self, name: str, load: Callable[[], np.ndarray], key: str | None = None,
            remember: bool = True) -> Features:
        """Features of the picture called ``name`` in this run; ``load`` reads it (gray uint8).

        ``key`` is its store key; None computes ``content_key`` of the loaded picture.
        ``remember`` holds the result in memory for the next ``get`` of ``name``. Thread-safe.
        """
        with self._lock:
            if name in self.memory:
                return self.memory[name]
            picture_lock = self._picture_locks.setdefault(name, threading.Lock())
        with picture_lock:
            with self._lock:  # another thread may have made it meanwhile
                if name in self.memory:
                    return self.memory[name]
            feats = self._load_or_extract(load, key)
            if remember:
                with self._lock:
                    if self.keep is not None and len(self.memory) >= self.keep:
                        self.memory.pop(next(iter(self.memory)))
                    self.memory[name] = feats
        return feats

    def _load_or_extract(self, load: Callable[[], np.ndarray], key: str | None) -> Features:
        image = None
        path = None
        if self.folder is not None:
            if key is None:
                image = load()
                key = content_key(image)
            path = self.folder / f"{key}.npz"
        if path is not None and path.is_file():
            feats, seconds = read_features(path)
            if seconds is not None:
                self.times.append(seconds)
            return feats
        if image is None:
            image = load()
        t0 = time.perf_counter()
        with self._extract_lock:
            feats = as_features(self.extractor(image))
        seconds = time.perf_counter() - t0
        self.times.append(seconds)
        self.measured.append(seconds)
        if path is not None:
            write_features(path, feats, seconds)
        return feats
