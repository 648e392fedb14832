"""The project's networks as extractors: DRKF, its base, RKF and MOFA, by shipped name or path.

``weights`` is a shipped name (``drkf``, ``drkf-v1``, ``base``...; see
``drkf_sfm.models.available_weights``) or a path to a ``.pt`` file; ``mofa`` > 0 wraps the
network in MOFA with that many rotations; ``upsample`` runs the network on the image enlarged
by that factor (capped at ``MAX_NETWORK_SIDE``) and maps the keypoints back, as COLMAP's SIFT
starts from an upsampled octave; the keypoint settings go to ``models.keypoints``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from ...errors import UserError
from .base import Extractor, ExtractorUnavailable, file_sha1, finalize, resolve_device, settings_suffix

MAX_NETWORK_SIDE = 3200  # never enlarge beyond this long side (memory on large frames)
KEYPOINT_SETTINGS = ("nms_radius", "border", "threshold", "subpixel")


def weights_path(weights: str) -> Path:
    """The file behind a shipped weights name or a path."""
    from ...models import WEIGHTS_DIR

    path = Path(weights).expanduser()
    return path if path.suffix else WEIGHTS_DIR / f"{weights}.pt"


class ModelExtractor(Extractor):
    """A loaded network (or MOFA) with an ``extract`` method, run on ``device``, on the image
    enlarged by ``upsample`` (never shrunk)."""

    default_conf = {"max_keypoints": 4096, "upsample": 1.0, "nms_radius": 2, "border": 4,
                    "threshold": 0.0, "subpixel": True}
    thread_safe = True  # forward passes under no_grad share only read-only weights

    def __init__(self, model: torch.nn.Module, name: str, max_keypoints: int = 4096,
                 device: str = "auto", weights: str | Path | None = None, upsample: float = 1.0,
                 **settings):
        super().__init__({"name": name, "max_keypoints": max_keypoints, "upsample": upsample,
                          **settings}, device)
        self.upsample = float(self.conf["upsample"])
        if not self.upsample >= 1.0:
            raise UserError(f"upsample must be at least 1, not {self.upsample}")
        self.weights = Path(weights) if weights else None
        self.device = resolve_device(device)
        self.model = model.eval().to(self.device)
        cfg = getattr(getattr(model, "model", model), "cfg", None)
        self.descriptor_dim = int(getattr(cfg, "desc_dim", 0))
        # only what differs from models.keypoints' defaults, so any model with an
        # ``extract(image, max_keypoints)`` works
        self.keypoint_settings = {k: self.conf[k] for k in KEYPOINT_SETTINGS
                                  if self.conf[k] != ModelExtractor.default_conf[k]}

    @property
    def fingerprint(self) -> str:
        if self.weights is None or not self.weights.is_file():
            return super().fingerprint
        return model_fingerprint(self.name, self.max_keypoints, self.upsample, file_sha1(self.weights),
                                 {k: v for k, v in self.conf.items() if k in KEYPOINT_SETTINGS})

    @torch.no_grad()
    def _extract(self, gray: np.ndarray) -> dict[str, np.ndarray]:
        h, w = gray.shape
        factor = max(1.0, min(self.upsample, MAX_NETWORK_SIDE / max(h, w)))
        if factor > 1.0:
            gray = cv2.resize(gray, (round(w * factor), round(h * factor)), interpolation=cv2.INTER_LINEAR)
        image = torch.from_numpy(gray).to(self.device, torch.float32).div_(255.0)[None, None]
        out = self.model.extract(image, max_keypoints=self.max_keypoints, **self.keypoint_settings)
        kp, scores, desc = (out[k].detach().cpu().numpy() for k in ("keypoints", "scores", "descriptors"))
        if factor > 1.0:  # pixel centres: x_image + 0.5 = (x_network + 0.5) / scale
            kp = (kp + 0.5) / np.array([gray.shape[1] / w, gray.shape[0] / h], np.float32) - 0.5
        return finalize(kp, scores, desc, self.max_keypoints)


    @torch.no_grad()
    def describe(self, gray: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        if self.upsample != 1.0 or not hasattr(self.model, "cfg"):
            raise NotImplementedError(f"{self.name}: describing given points needs the plain "
                                      "network at upsample 1 (not MOFA)")
        image = torch.from_numpy(np.ascontiguousarray(gray)).to(self.device, torch.float32).div_(255.0)
        maps = self.model.dense(image[None, None], grid=False)
        xy = torch.from_numpy(np.asarray(keypoints, np.float32)).to(self.device)
        return maps["describe"](xy[None])[0].t().cpu().numpy()


def model_fingerprint(name: str, max_keypoints: int, upsample: float, digest: str,
                      settings: dict[str, Any] | None = None) -> str:
    """Cache id of a network extractor; non-default keypoint settings are part of it."""
    extra = settings_suffix(settings or {}, ModelExtractor.default_conf)
    return f"{Path(name).stem}-n{max_keypoints}-x{upsample:g}{extra}-{digest}"


class DRKFExtractor(ModelExtractor):
    """A network of this project built from a conf: ``weights`` (shipped name or path), ``mofa``."""

    default_conf = {**ModelExtractor.default_conf, "weights": "drkf", "mofa": 0}

    def __init__(self, conf: dict[str, Any] | None = None, device: str = "auto", **overrides):
        from ...models import MOFA, load_model

        conf = {**self.default_conf, **(conf or {}), **overrides}
        self.check(conf)
        path = weights_path(conf["weights"])
        model = load_model(str(path), device="cpu").for_inference()
        if conf["mofa"]:
            model = MOFA(model, int(conf["mofa"]))
        settings = {k: v for k, v in conf.items() if k not in ("weights", "mofa")}
        name = settings.pop("name", None) or (str(path) if Path(conf["weights"]).suffix else conf["weights"])
        super().__init__(model, name, device=device, weights=path, **settings)
        self.conf.update(weights=conf["weights"], mofa=conf["mofa"])

    @classmethod
    def version(cls, conf: dict[str, Any]) -> str:
        path = weights_path(conf.get("weights", cls.default_conf["weights"]))
        return file_sha1(path) if path.is_file() else ""

    @classmethod
    def check(cls, conf: dict[str, Any]) -> None:
        from ...models import available_weights

        weights = conf.get("weights", cls.default_conf["weights"])
        path = weights_path(weights)
        if path.is_file():
            return
        if Path(weights).suffix:
            raise UserError(f"weights file {path} does not exist")
        raise ExtractorUnavailable(
            f"weights unavailable: no weights {weights!r} (shipped: {available_weights() or 'none'}); "
            "produce them with `python pipelines/train_drkf.py`")

    @property
    def fingerprint(self) -> str:
        return model_fingerprint(self.name, self.max_keypoints, self.upsample, self.version(self.conf),
                                 {k: v for k, v in self.conf.items() if k in KEYPOINT_SETTINGS})
