"""Named extraction confs (hloc style) and the two functions that name and identify them.

A conf is ``{"output", "model": {"name", **settings}, "preprocessing": {"grayscale",
"resize_max", "interpolation"}}``. The ``model`` section goes to the extractor as it is, so any
setting of its ``default_conf`` (NMS radius, upsampling, weights...) can be set from a conf;
``output`` encodes the settings, so files made with different settings never collide.
``get(name)`` returns a fresh copy: the named confs are never mutated in place.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

DEFAULT = "drkf-v3-wide"  # reconstruct's features (docs/results/sfm.md, "The default")
DEFAULT_PREPROCESSING = {"grayscale": True, "resize_max": 1600, "interpolation": "cv2_area"}


def _conf(name: str) -> dict[str, Any]:
    return {"output": f"feats-{name}-n4096-r1600", "model": {"name": name, "max_keypoints": 4096},
            "preprocessing": dict(DEFAULT_PREPROCESSING)}


NAMES = ("drkf", "drkf-v1", "drkf-v3", "drkf-v3-wide", "drkf-mofa", "base", "rkf", "mofa", "sift", "orb", "akaze",
         "colmap-sift", "aliked-n16", "aliked-n16rot", "disk", "xfeat")


def get(name: str, max_keypoints: int | None = None, resize_max: int | None | str = "default",
        **model_settings) -> dict[str, Any]:
    """The conf of extractor ``name`` (a registry name, plugin or ``.pt`` path), optionally with
    another keypoint budget, resize limit (None: never resize) or model settings."""
    conf = copy.deepcopy(_conf(name)) if name in NAMES else _conf(name)
    if name.endswith(".pt"):
        conf["model"]["name"] = str(Path(name).expanduser().resolve())
    if max_keypoints is not None:
        conf["model"]["max_keypoints"] = int(max_keypoints)
    if resize_max != "default":
        conf["preprocessing"]["resize_max"] = int(resize_max) if resize_max else None
    conf["model"].update(model_settings)
    conf["output"] = output_name(conf)
    return conf


def output_name(conf: dict[str, Any]) -> str:
    """``feats-<name>-n<max_keypoints>[-r<resize_max>][-<setting><value>...]``."""
    model = conf["model"]
    name = model["name"]
    stem = Path(name).stem if str(name).endswith(".pt") else name
    r = conf.get("preprocessing", {}).get("resize_max")
    extra = "".join(f"-{k}{v}" for k, v in sorted(model.items())
                    if k not in ("name", "max_keypoints", "version"))
    return f"feats-{stem}-n{model.get('max_keypoints', 4096)}" + (f"-r{r}" if r else "") + extra


def identity(conf: dict[str, Any]) -> str:
    """Canonical JSON of a conf, the string stored in (and compared against) output files."""
    return json.dumps(conf, sort_keys=True, separators=(",", ":"))
