"""The extractor contract: one base class, the common output format, and shared helpers.

Every extractor returns ``keypoints`` float32 (N, 2) x, y in the pixels of the image it was
given (top-left pixel centre = 0, 0), ``scores`` float32 (N) and ``descriptors`` float32 (N, D)
with unit L2 norm, sorted by decreasing score with a deterministic tie-break, at most
``max_keypoints`` of them (``finalize``).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import importlib.util
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from ...errors import UserError


class ExtractorUnavailable(UserError):
    """The extractor needs weights or an optional package that is not installed."""


def resolve_device(device: str = "auto") -> torch.device:
    """``auto`` means CUDA when available, else CPU."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise UserError(f"unknown device {device!r} (use auto, cpu or cuda)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"device {device!r} requested but CUDA is not available")
    return dev


def finalize(keypoints, scores, descriptors, max_keypoints: int) -> dict[str, np.ndarray]:
    """Common output contract: dtypes, shapes, unit descriptors, deterministic order, top-k."""
    kp = np.asarray(keypoints, np.float32).reshape(-1, 2)
    sc = np.asarray(scores, np.float32).reshape(-1)
    desc = np.asarray(descriptors, np.float32)
    if desc.ndim != 2 or len(desc) != len(kp):
        raise ValueError(f"descriptors must be (N={len(kp)}, D), got {desc.shape}")
    # Scores first, then position: OpenCV's multithreaded detectors emit in varying order.
    order = np.lexsort((kp[:, 1], kp[:, 0], -sc)) if len(kp) else np.zeros(0, np.int64)
    if max_keypoints and max_keypoints > 0:
        order = order[:max_keypoints]
    kp, sc, desc = kp[order], sc[order], desc[order]
    norm = np.linalg.norm(desc, axis=1, keepdims=True)
    desc = desc / np.maximum(norm, 1e-12)
    return {"keypoints": np.ascontiguousarray(kp), "scores": np.ascontiguousarray(sc),
            "descriptors": np.ascontiguousarray(desc, dtype=np.float32)}


class Extractor:
    """Base class: ``extractor(gray uint8 (H, W)) -> dict`` of numpy arrays (module docstring).

    Subclasses set ``default_conf`` (every setting, so a conf can set any of them),
    ``requires`` (optional packages) and implement ``_extract``; ``version(conf)`` says what
    decides the output besides the conf (a weights digest or a library version). Set
    ``thread_safe`` when one instance may extract in several threads at once (a torch
    network in eval mode does; OpenCV and COLMAP detector objects are not promised to): the
    stage then runs one image per core on the CPU.
    """

    name: str = ""
    descriptor_dim: int = 0
    default_conf: ClassVar[dict[str, Any]] = {"max_keypoints": 4096}
    requires: ClassVar[tuple[str, ...]] = ()
    thread_safe: ClassVar[bool] = False

    def __init__(self, conf: dict[str, Any] | None = None, device: str = "auto", **overrides):
        conf = {**self.default_conf, **(conf or {}), **overrides}
        unknown = set(conf) - set(self.default_conf) - {"name", "version"}
        if unknown:
            raise UserError(f"unknown setting(s) {sorted(unknown)} for extractor "
                            f"{conf.get('name', self.name)!r}; it takes {sorted(self.default_conf)}")
        self.conf = conf
        self.name = str(conf.get("name") or self.name)
        self.max_keypoints = int(conf["max_keypoints"])
        self.device_name = device

    @classmethod
    def version(cls, conf: dict[str, Any]) -> str:
        """What decides this extractor's output besides its conf (weights digest, library)."""
        return ""

    @classmethod
    def check(cls, conf: dict[str, Any]) -> None:
        """Raise ``ExtractorUnavailable`` if a required package is missing (nothing is built)."""
        for package in cls.requires:
            if importlib.util.find_spec(package) is None:
                raise ExtractorUnavailable(
                    f"extractor {conf.get('name', cls.name)!r} needs the optional package {package}; "
                    f"install it with `pip install --no-deps {package.replace('_', '-')}` "
                    "(see docs/benchmarks.md, benchmark environment)")

    def __call__(self, gray: np.ndarray) -> dict[str, np.ndarray]:
        if gray.dtype != np.uint8 or gray.ndim != 2:
            raise ValueError(f"expected a uint8 (H, W) image, got {gray.dtype} {gray.shape}")
        return self._extract(np.ascontiguousarray(gray))

    def _extract(self, gray: np.ndarray) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def describe(self, gray: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        """Unit descriptors (N, D) of the image at given pixel positions ``keypoints`` (N, 2)
        (the extractor's own descriptor, not its detector); what fitting a steerer needs.
        Extractors that cannot describe arbitrary points raise ``NotImplementedError``."""
        raise NotImplementedError(f"{self.name} does not describe given points")

    @property
    def fingerprint(self) -> str:
        """Short id of what this extractor computes, for on-disk caches: name, budget and
        ``version`` (so a retrained model or a new library never reuses stale files)."""
        return plain_fingerprint(self.name, self.max_keypoints, self.version(self.conf)) + \
            settings_suffix(self.conf, self.default_conf)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, max_keypoints={self.max_keypoints})"


def settings_suffix(conf: dict[str, Any], defaults: dict[str, Any]) -> str:
    """``-key value`` for every setting that differs from its default (names of outputs and caches)."""
    skip = ("name", "version", "max_keypoints", "weights", "mofa", "upsample")
    return "".join(f"-{k}{conf[k]}" for k in sorted(conf)
                   if k not in skip and k in defaults and conf[k] != defaults[k])


def plain_fingerprint(name: str, max_keypoints: int, version: str) -> str:
    return f"{name}-n{max_keypoints}" + (f"-{version}" if version else "")


def file_sha1(path: Path) -> str:
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()[:10]


def package_version(dist: str) -> str:
    try:
        return dist + importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return dist


def import_optional(package: str, name: str):
    try:
        return importlib.import_module(package)
    except ImportError as e:
        raise ExtractorUnavailable(
            f"extractor {name!r} needs the optional package {package} ({e}); install it with "
            f"`pip install --no-deps {package.replace('_', '-')}` (see docs/benchmarks.md)") from None
