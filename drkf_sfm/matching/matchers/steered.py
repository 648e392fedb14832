"""Steered mutual nearest neighbours: one extraction per photo, matched at every turn.

The descriptors of image 0 are steered (``drkf_sfm.steerers``) to each power k = 0..order-1,
i.e. as they would read had image 0 been turned k steps of 360 / order degrees
counter-clockwise, and matched against image 1. A drone pair shares one in-plane rotation over the whole photo, so one power per pair:

- ``max-matches`` (default): mutual NN at every power, keep the power with the most matches;
- ``subset``: the power is chosen so on the ``subset`` best-scored keypoints of each image, then
  everything is matched once at that power (about plain mutual NN's cost);
- ``max-sim``: the elementwise maximum of the steered similarity matrices, then mutual NN on it
  (the reference code's matcher; no single power, per match the best one).

The chosen power is returned as the pair's ``steer_power`` (matches.h5 stores it per pair).
``steerer``: ``auto`` (the shipped steerer of the features the file was made with, resolved by
the matching stage), a shipped name or a ``.npz`` path.
"""

from __future__ import annotations

import math
import threading
from types import MappingProxyType

import torch

from ...errors import UserError
from .base import BaseMatcher, Features
from .mutual_nn import mutual_nn

MODES = ("max-matches", "subset", "max-sim")


class SteeredMutualNN(BaseMatcher):
    """Mutual NN over steerer powers; settings: ``steerer``, ``mode``, ``subset``, ``ratio``,
    ``max_distance`` (as ``mutual-nn``'s)."""

    default_conf = MappingProxyType({"steerer": "auto", "mode": "max-matches", "subset": 1024,
                                     "ratio": None, "max_distance": None})
    thread_safe = True

    def check_conf(self) -> None:
        if self.conf["mode"] not in MODES:
            raise UserError(f"steered matcher mode must be one of {', '.join(MODES)}, not {self.conf['mode']!r}")
        if not (isinstance(self.conf["subset"], int) and self.conf["subset"] > 0):
            raise UserError(f"subset must be a positive number of keypoints, not {self.conf['subset']}")
        if self.conf["mode"] == "max-sim" and (self.conf["ratio"] or self.conf["max_distance"]):
            raise UserError("max-sim takes neither a ratio nor a distance limit")
        self._steerer = None

    def output_suffix(self) -> str:
        mode = {"max-matches": "", "subset": f"-subset{self.conf['subset']}", "max-sim": "-maxsim"}
        r, d = self.conf["ratio"], self.conf["max_distance"]
        return mode[self.conf["mode"]] + (f"-r{r:g}" if r else "") + (f"-d{d:g}" if d else "")

    def bind_features(self, features_name: str | None) -> dict:
        """The settings with ``steerer: auto`` replaced by the features' own shipped steerer."""
        if self.conf["steerer"] != "auto":
            return {}
        if not features_name:
            raise UserError("steerer 'auto' needs features made by drkf-sfm extract (their conf "
                            "names the extractor); give the steerer explicitly")
        from ...steerers import resolve

        resolve(features_name)  # a clear error now, not in every worker
        return {"steerer": features_name}

    def version(self) -> str:
        """The steerer file's digest, so new matrices never extend an old matches file."""
        from ...features.extractors.base import file_sha1
        from ...steerers.steerer import path_of

        path = path_of(str(self.conf["steerer"]))
        return file_sha1(path) if path is not None and path.is_file() else ""

    @property
    def steerer(self):
        if self._steerer is None:
            if self.conf["steerer"] == "auto":
                raise UserError("steerer 'auto' is resolved from a features file by the matching "
                                "stage; name the steerer (e.g. steerer='aliked-n16rot') to match tensors")
            from ...steerers import resolve

            self._steerer = resolve(str(self.conf["steerer"]))
        return self._steerer

    def prepare(self, features: Features) -> Features:
        d = features["descriptors"].float()
        if d.shape[1] != self.steerer.dim:
            raise UserError(f"steerer {self.conf['steerer']!r} is for {self.steerer.dim}-dimensional "
                            f"descriptors, these have {d.shape[1]}")
        return {**features, "descriptors": d}

    def _powers(self, d0: torch.Tensor) -> list[torch.Tensor]:
        return [self.steerer.steer(d0, k) for k in range(self.steerer.order)]

    def _mnn(self, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mutual NN with this thread's reused product buffer (as ``MutualNN``)."""
        local = self.__dict__.get("_local") or self.__dict__.setdefault("_local", threading.local())
        workspace = local.__dict__.setdefault("workspace", [])
        return mutual_nn(a, b, self.conf["ratio"], self.conf["max_distance"], workspace=workspace)

    def match(self, data0: Features, data1: Features):
        d0, d1 = data0["descriptors"], data1["descriptors"]
        mode = self.conf["mode"]
        if mode == "max-sim":
            return (*max_similarity_mnn(self._powers(d0), d1), {})
        if mode == "subset":
            n = self.conf["subset"]
            counts = [int((self._mnn(s, d1[:n])[0] >= 0).sum()) for s in self._powers(d0[:n])]
            k = max(range(len(counts)), key=lambda i: (counts[i], -i))
            m0, s0 = self._mnn(self.steerer.steer(d0, k), d1)
            return m0, s0, {"steer_power": k}
        best = None
        for k, s in enumerate(self._powers(d0)):
            m0, s0 = self._mnn(s, d1)
            count = int((m0 >= 0).sum())
            if best is None or count > best[0]:
                best = (count, k, m0, s0)
        return best[2], best[3], {"steer_power": best[1]}


@torch.no_grad()
def max_similarity_mnn(steered0: list[torch.Tensor], d1: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Mutual NN on ``max_k steered0[k] @ d1.T`` (unit descriptors): ``matches0``, ``scores0``
    = (1 + cos) / 2 as mutual NN's; ties go to the first row / column."""
    n, m = steered0[0].shape[0], d1.shape[0]
    matches0 = torch.full((n,), -1, dtype=torch.int64)
    scores0 = torch.zeros(n, dtype=torch.float32)
    if n == 0 or m == 0:
        return matches0, scores0
    sim = torch.full((n, m), -math.inf)
    for s in steered0:
        torch.maximum(sim, s @ d1.T, out=sim)
    best, j = sim.max(dim=1)
    i_of_col = sim.argmax(dim=0)
    mutual = i_of_col[j] == torch.arange(n)
    matches0[mutual] = j[mutual]
    scores0[mutual] = ((1 + best[mutual]) / 2).clamp(0, 1)
    return matches0, scores0
