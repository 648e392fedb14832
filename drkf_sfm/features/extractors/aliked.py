"""ALIKED (``aliked-n16``, ``aliked-n16rot``), the project's own torch port of the released
network (``drkf_sfm.models.aliked``) with the released weights shipped in the package: no
torchvision, no optional package. Detection threshold 0, so it keeps the top
``max_keypoints``; a smaller working size is the conf's ``preprocessing.resize_max``."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .base import Extractor, ExtractorUnavailable, file_sha1, finalize, resolve_device


def _weights(name: str):
    from ...models.aliked import ALIKED_WEIGHTS_DIR

    return ALIKED_WEIGHTS_DIR / f"{name}.pt"


class ALIKED(Extractor):
    """The weights are chosen by the name: ``aliked-n16`` or ``aliked-n16rot``."""

    name = "aliked-n16rot"
    descriptor_dim = 128
    thread_safe = True  # eval-mode forward passes share only read-only weights

    def __init__(self, conf: dict[str, Any] | None = None, device: str = "auto", **overrides):
        from ...models.aliked import load_aliked

        super().__init__(conf, device, **overrides)
        self.check(self.conf)
        self.device = resolve_device(device)
        self.model = load_aliked(self.name, self.device)

    @classmethod
    def check(cls, conf: dict[str, Any]) -> None:
        name = conf.get("name", cls.name)
        if not _weights(name).is_file():
            raise ExtractorUnavailable(f"no shipped ALIKED weights {name!r}; write them with "
                                       "`python pipelines/convert_aliked.py`")

    @classmethod
    def version(cls, conf: dict[str, Any]) -> str:
        path = _weights(conf.get("name", cls.name))
        return file_sha1(path) if path.is_file() else ""

    def _image(self, gray: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(gray).to(self.device, torch.float32).div_(255.0)[None, None]

    @torch.no_grad()
    def describe(self, gray: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        fmap, _ = self.model.dense(self._image(np.ascontiguousarray(gray)).expand(-1, 3, -1, -1))
        xy = torch.from_numpy(np.asarray(keypoints, np.float32)).to(self.device)
        return self.model.describe(fmap[0], xy).cpu().numpy()

    @torch.no_grad()
    def _extract(self, gray: np.ndarray) -> dict[str, np.ndarray]:
        out = self.model.extract(self._image(gray), max_keypoints=self.max_keypoints)
        return finalize(out["keypoints"].cpu().numpy(), out["scores"].cpu().numpy(),
                        out["descriptors"].cpu().numpy(), self.max_keypoints)
