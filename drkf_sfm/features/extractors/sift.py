"""OpenCV SIFT with RootSIFT descriptors (L1, then square root), so L2 matching is Hellinger
matching; ``scores`` are the detector responses."""

from __future__ import annotations

import cv2
import numpy as np

from .base import Extractor, finalize


class SIFT(Extractor):
    name = "sift"
    descriptor_dim = 128
    default_conf = {"max_keypoints": 4096, "contrast_threshold": 0.04, "edge_threshold": 10.0}

    def __init__(self, conf=None, device: str = "auto", **overrides):
        super().__init__(conf, device, **overrides)
        self.detector = cv2.SIFT_create(nfeatures=self.max_keypoints,
                                        contrastThreshold=float(self.conf["contrast_threshold"]),
                                        edgeThreshold=float(self.conf["edge_threshold"]))

    @classmethod
    def version(cls, conf) -> str:
        return f"cv{cv2.__version__}"

    def _extract(self, gray: np.ndarray) -> dict[str, np.ndarray]:
        kps, desc = self.detector.detectAndCompute(gray, None)
        xy = np.array([k.pt for k in kps], np.float32).reshape(len(kps), 2)
        sc = np.array([k.response for k in kps], np.float32).reshape(len(kps))
        if desc is None or len(kps) == 0:
            desc = np.zeros((0, self.descriptor_dim), np.float32)
        else:
            desc = desc.astype(np.float32)
            desc /= np.maximum(desc.sum(1, keepdims=True), 1e-12)
            desc = np.sqrt(desc)
        return finalize(xy, sc, desc, self.max_keypoints)
