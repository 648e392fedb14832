"""COLMAP's SIFT through ``pycolmap.FeatureExtractor`` (CPU unless a CUDA build and device).

Its keypoints use the (0.5, 0.5) pixel-centre convention and are shifted by -0.5 here. COLMAP
gives no detector response; its own ``max_num_features`` cut keeps the coarsest scales, so the
scale serves as the score.
"""

from __future__ import annotations

import numpy as np

from .base import Extractor, finalize, package_version


class ColmapSIFT(Extractor):
    name = "colmap-sift"
    descriptor_dim = 128

    def __init__(self, conf=None, device: str = "auto", **overrides):
        super().__init__(conf, device, **overrides)
        import pycolmap

        options = pycolmap.FeatureExtractionOptions()
        options.sift.max_num_features = self.max_keypoints
        options.max_image_size = -1  # we resize before extraction; COLMAP must not resize again
        options.num_threads = 1
        dev = {"auto": pycolmap.Device.auto, "cpu": pycolmap.Device.cpu}.get(device, pycolmap.Device.cuda)
        self.extractor = pycolmap.FeatureExtractor.create(options, dev)

    @classmethod
    def version(cls, conf) -> str:
        return package_version("pycolmap")

    def _extract(self, gray: np.ndarray) -> dict[str, np.ndarray]:
        keypoints, descriptors = self.extractor.extract_from_uint8_array(gray)
        xy = np.array([(k.x - 0.5, k.y - 0.5) for k in keypoints], np.float32).reshape(-1, 2)
        sc = np.array([k.compute_scale() for k in keypoints], np.float32)
        desc = np.asarray(descriptors.data, np.float32).reshape(len(xy), self.descriptor_dim)
        return finalize(xy, sc, desc, self.max_keypoints)
