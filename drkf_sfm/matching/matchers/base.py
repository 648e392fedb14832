"""The contract every matcher plug-in follows (hloc's ``BaseModel`` for matchers, minus torch.nn).

A matcher is a class with a ``default_conf``; an instance holds ``conf`` = the defaults updated
by the settings it was made with (unknown settings are a ``UserError``). The matching stage
calls ``prepare`` once per image (cached, so per-image work such as norms is not repeated for
every pair) and ``match`` once per pair; ``__call__`` does both for two descriptor tensors.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Any, ClassVar, Mapping

import torch

from ...errors import UserError

Features = dict[str, torch.Tensor]

# Keys of the flat conf recorded in matches.h5 (see ``confs.file_conf``), so no setting may use them.
RESERVED = frozenset({"name", "output", "matcher", "features", "version"})


class BaseMatcher:
    """Matches two images' local features into hloc's ``matches0`` / ``matching_scores0``.

    Subclasses set ``default_conf`` and ``required_inputs`` (datasets of features.h5 the stage
    loads, as tensors on the device: ``descriptors`` (N, D), ``keypoints`` (N, 2), ``scores``
    (N), ``image_size`` (2,)) and implement ``match``; ``check_conf`` validates settings.
    Set ``thread_safe`` when ``match`` keeps no state between calls (or only per thread).
    """

    default_conf: ClassVar[Mapping[str, Any]] = MappingProxyType({})
    required_inputs: ClassVar[tuple[str, ...]] = ("descriptors",)
    # True if ``match`` may run in several threads at once (no shared mutable state): the
    # stage then matches one pair per core on the CPU.
    thread_safe: ClassVar[bool] = False

    def __init__(self, conf: Mapping[str, Any] | None = None, name: str | None = None):
        conf = dict(conf or {})
        self.name = str(conf.pop("name", None) or name or type(self).__name__)
        unknown = sorted(set(conf) - set(self.default_conf))
        if unknown:
            raise UserError(f"matcher {self.name!r} has no setting {', '.join(unknown)} "
                            f"(settings: {', '.join(sorted(self.default_conf)) or 'none'})")
        clash = sorted(RESERVED & set(self.default_conf))
        if clash:
            raise TypeError(f"{type(self).__name__}.default_conf uses reserved keys {clash}")
        self.conf: dict[str, Any] = {**self.default_conf, **conf}
        self.check_conf()

    def check_conf(self) -> None:
        """Raise ``UserError`` for settings out of range (nothing to check by default)."""

    def version(self) -> str:
        """What the outputs depend on besides ``conf`` (weights digest, library version).

        Recorded in matches.h5, so a file is never extended by a different matcher build.
        Empty for a matcher whose output is fixed by its settings alone.
        """
        return ""

    def output_suffix(self) -> str:
        """The settings as a file-name suffix, e.g. ``-r0.9``; default: ``-key=value`` for
        every setting that differs from ``default_conf``."""
        return "".join(f"-{k}{v}" for k, v in sorted(self.conf.items())
                       if self.default_conf.get(k) != v)

    def prepare(self, features: Features) -> Features:
        """Per-image work done once (the stage caches the result); default: as loaded."""
        return features

    def match(self, data0: Features, data1: Features) -> tuple:
        """``matches0`` int64 (N0,) (index into image 1, -1 for none) and ``scores0`` float32
        (N0,) (0 where unmatched), on the device of ``data0``'s tensors; optionally a third
        item, a dict of numbers about the pair (e.g. ``steer_power``), stored as attributes of
        the pair's group in matches.h5."""
        raise NotImplementedError

    def bind_features(self, features_name: str | None) -> dict:
        """Settings to change once the features are known (their extractor's name), e.g. a
        steerer chosen by the features; default: none."""
        return {}

    def __call__(self, desc0: torch.Tensor, desc1: torch.Tensor, **inputs: torch.Tensor
                 ) -> tuple:
        """Match (N, D) and (M, D) descriptors; other inputs as ``keypoints0=...``, ``scores1=...``."""
        def side(desc, k):
            feats = {key[:-1]: v for key, v in inputs.items() if key.endswith(k)}
            return self.prepare({**feats, "descriptors": desc})
        return self.match(side(desc0, "0"), side(desc1, "1"))
