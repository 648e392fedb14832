"""OpenCV's binary features, ORB and AKAZE, as float descriptors.

Bits b are stored as (2b - 1) / sqrt(D): for such vectors squared L2 distance = 4 * Hamming / D,
so the L2 matchers do Hamming matching. ORB keeps OpenCV's default 31 px border.
"""

from __future__ import annotations

import cv2
import numpy as np

from .base import Extractor, ExtractorUnavailable, finalize


class _Binary(Extractor):
    def _make(self):
        raise NotImplementedError

    def __init__(self, conf=None, device: str = "auto", **overrides):
        super().__init__(conf, device, **overrides)
        self.check(self.conf)
        self.detector = self._make()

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
            bits = np.unpackbits(desc, axis=1).astype(np.float32)
            desc = (2.0 * bits - 1.0) / np.sqrt(bits.shape[1])
        return finalize(xy, sc, desc, self.max_keypoints)


class ORB(_Binary):
    name = "orb"
    descriptor_dim = 256

    def _make(self):
        return cv2.ORB_create(nfeatures=self.max_keypoints)


class AKAZE(_Binary):
    name = "akaze"
    descriptor_dim = 61 * 8

    @classmethod
    def check(cls, conf) -> None:
        if not hasattr(cv2, "AKAZE_create"):  # OpenCV 5 moved AKAZE out of the main package
            raise ExtractorUnavailable(
                f"extractor 'akaze' is not in this OpenCV build ({cv2.__version__}); "
                "OpenCV 4.x (opencv-python-headless<5) has it")

    def _make(self):
        return cv2.AKAZE_create()
