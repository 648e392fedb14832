"""Extraction stage: an image folder -> features.h5 (hloc layout, see ``h5io``).

Images are resized (INTER_AREA) so the long side is at most ``resize_max`` before the
extractor sees them; large JPEGs are already decoded at 1/2-1/8 size by libjpeg
(``images.read_image_reduced``), which bounds memory for 12000x9000 frames. Keypoints are then
mapped back to original pixels. The stage resumes: images already complete in the file are skipped.
On the CPU a ``thread_safe`` extractor (the project's networks) runs one image per core, each
on one PyTorch thread (``executor.ThreadExecutor`` says why); this process writes the results
in the images' order, whatever the number of workers.
"""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from ..errors import UserError
from ..executor import local_executor, one_torch_thread, ordered, shards, worker_cached
from . import confs as named_confs
from . import h5io
from .confs import identity
from .extractors import (check_extractor, conf_version, extractor_class, get_extractor,
                         resolve_device)
from .images import ImageReadError, check_image_dir, list_images, read_image_reduced

logger = logging.getLogger(__name__)

MIN_SIDE = 8  # one network cell; smaller images give no usable features
EXTRACT_SHARD = 4  # images per cluster task: a killed worker loses little


def resize_image(image: np.ndarray, resize_max: int | None) -> np.ndarray:
    """Shrink ``image`` with INTER_AREA so its long side is <= ``resize_max`` (never enlarge).

    Each side is rounded separately, as in hloc, so the two axes may scale slightly differently.
    """
    h, w = image.shape[:2]
    if not resize_max or max(h, w) <= resize_max:
        return image
    scale = resize_max / max(h, w)
    size = (max(1, int(round(w * scale))), max(1, int(round(h * scale))))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def rescale_keypoints(keypoints: np.ndarray, original_size: tuple[int, int],
                      resized_size: tuple[int, int]) -> np.ndarray:
    """Map (N, 2) x, y from resized to original pixels: (kp + 0.5) * s - 0.5 per axis.

    Sizes are (width, height). With pixel centres at integer coordinates, pixel edges are at
    -0.5, so the map that sends image edges to image edges shifts by half a pixel.
    """
    s = np.array([original_size[0] / resized_size[0], original_size[1] / resized_size[1]],
                 np.float64)
    return ((keypoints.astype(np.float64) + 0.5) * s - 0.5).astype(np.float32)


def resolve_conf(conf: str | dict, max_keypoints: int | None = None,
                 resize_max: int | None | str = "default") -> dict:
    """A full conf from a name, a ``.pt`` path or a conf dict, with the extractor's ``version``
    (weights digest or library) recorded so that new weights never extend an old file."""
    if isinstance(conf, str):
        conf = named_confs.get(conf, max_keypoints, resize_max)
    else:
        conf = {"preprocessing": dict(named_confs.DEFAULT_PREPROCESSING), **conf}
        conf["model"] = dict(conf["model"])
        conf["preprocessing"] = dict(conf["preprocessing"])
        if max_keypoints is not None:
            conf["model"]["max_keypoints"] = int(max_keypoints)
        if resize_max != "default":
            conf["preprocessing"]["resize_max"] = int(resize_max) if resize_max else None
        conf.setdefault("output", named_confs.output_name(conf))
    check_extractor(conf["model"])
    version = conf_version(conf["model"])
    if version:
        conf["model"]["version"] = version
    return conf


def main(conf: str | dict, image_dir: Path, export_path: Path, image_list: list[str] | None = None,
         resize_max: int | None | str = "default", max_keypoints: int | None = None,
         device: str = "auto", overwrite: bool = False, executor=None,
         workers: int | None = None) -> Path:
    """Extract features ``conf`` (a name from ``confs``, a ``.pt`` path or a conf dict) for the
    images of ``image_dir`` into ``export_path`` (hloc: ``extract_features.main``).

    ``resize_max`` / ``max_keypoints`` override the conf's. ``image_list``: names relative to
    ``image_dir`` (default: every image found). Unreadable or too small images are skipped with
    one warning each; returns ``export_path``. ``executor`` (``drkf_sfm.executor``): compute
    on a cluster's workers; this process still writes the file, in the same order.
    ``workers``: images extracted at once in this process (default: one per core on the CPU
    for a ``thread_safe`` extractor, else one).
    """
    image_dir, feature_path = Path(image_dir), Path(export_path)
    if max_keypoints is not None and max_keypoints < 1:
        raise UserError(f"--max-keypoints must be at least 1, not {max_keypoints}")
    if resize_max not in ("default", None) and resize_max < 0:
        raise UserError(f"--resize-max must be positive (or 0 for no resizing), not {resize_max}")
    check_image_dir(image_dir)  # also when image_list names the photos
    names = list_images(image_dir) if image_list is None else [Path(n).as_posix() for n in image_list]
    if not names:
        raise UserError(f"no images (jpg, jpeg, png, tif, tiff) in {image_dir}")
    cfg = resolve_conf(conf, max_keypoints, resize_max)
    resize_max = cfg["preprocessing"]["resize_max"]
    with h5io.open_output(feature_path, "features", identity(cfg), overwrite) as f:
        done = set(h5io.list_names(f))
        todo = [n for n in dict.fromkeys(names) if n not in done]
        if not todo:
            logger.info(f"all {len(names)} images already in {feature_path}")
            return feature_path
        if done:
            logger.info(f"resuming: {len(names) - len(todo)} of {len(names)} images already done")
        # Built lazily: resuming a finished run (or one where only unreadable images are
        # left) needs no weights.
        extractor = _Lazy(cfg["model"], device)
        skipped = 0
        with logging_redirect_tqdm():
            if executor is not None and executor.name != "local":
                results = ordered(executor, extract_shard, shards(todo, EXTRACT_SHARD),
                                  cfg["model"], str(image_dir), resize_max, device)
                for name, item in tqdm(results, total=len(todo), unit="img",
                                       desc=f"extract {cfg['output']} ({executor.name})"):
                    if not _write_one(f, name, item):
                        skipped += 1
            else:
                safe = extractor_class(cfg["model"]).thread_safe
                with local_executor(workers, safe, resolve_device(device)) as ex:
                    results = ordered(ex, _compute_shard, ([n] for n in todo), extractor,
                                      image_dir, resize_max)
                    for name, item in tqdm(results, total=len(todo), unit="img",
                                           desc=f"extract {cfg['output']}"):
                        if not _write_one(f, name, item):
                            skipped += 1
        if skipped:
            logger.warning(f"warning: skipped {skipped} of {len(todo)} images (see above)")
    return feature_path


class _Lazy:
    """The extractor, built on first use (once, whichever worker thread comes first)."""

    def __init__(self, model_conf: dict, device: str):
        self.args, self.extractor = (model_conf, None, device), None
        self.lock = threading.Lock()

    def __call__(self, gray: np.ndarray) -> dict:
        if self.extractor is None:
            with self.lock:
                if self.extractor is None:
                    self.extractor = get_extractor(*self.args)
        return self.extractor(gray)


def _compute_shard(names: list[str], extractor, image_dir: Path, resize_max: int | None
                   ) -> list[tuple[str, tuple | str]]:
    return [(n, compute_one(extractor, image_dir, n, resize_max)) for n in names]


def extract_shard(names: list[str], model_conf: dict, image_dir: str, resize_max: int | None,
                  device: str) -> list[tuple[str, tuple | str]]:
    """What a cluster worker runs (Dask and Ray pickle it by name): [(name, (features, size,
    uncertainty) or why it is skipped)] for ``names``, with the worker's own extractor
    (built once per process)."""
    one_torch_thread(resolve_device(device).type == "cpu")
    key = "extract" + json.dumps(model_conf, sort_keys=True, default=str) + device
    extractor = worker_cached(key, lambda: _Lazy(model_conf, device))
    return _compute_shard(names, extractor, Path(image_dir), resize_max)


def _write_one(f, name: str, item: tuple | str) -> bool:
    """Write what ``compute_one`` returned (or warn why the image is skipped)."""
    if isinstance(item, str):
        logger.warning(f"warning: skipping {name}: {item}")
        return False
    pred, size, uncertainty = item
    h5io.write_features(f, name, pred, size, uncertainty=uncertainty)
    return True


def compute_one(extractor, image_dir: Path, name: str, resize_max: int | None
                ) -> tuple[dict, tuple[int, int], float] | str:
    """(features, original (w, h), uncertainty) of one image, or why it is skipped; pure
    computation, so a distributed executor's workers run it too."""
    try:
        image, (w, h) = read_image_reduced(image_dir / name, resize_max)
    except ImageReadError as e:
        return e.reason
    small = resize_image(image, resize_max)
    del image  # the decoded frame can still be tens of MB
    sh, sw = small.shape
    if min(sh, sw) < MIN_SIDE:
        return (f"{w}x{h} px is smaller than {MIN_SIDE}x{MIN_SIDE} after resizing to "
                f"{sw}x{sh}")
    pred = extractor(small)
    pred["keypoints"] = rescale_keypoints(pred["keypoints"], (w, h), (sw, sh))
    mean_scale = float(np.mean([w / sw, h / sh]))
    if "scales" in pred:  # as hloc: feature sizes grow with the mean factor
        pred["scales"] = np.asarray(pred["scales"], np.float32) * mean_scale
    # hloc's triangulation noise: detector noise (1 px) times the mean resize factor.
    return pred, (w, h), mean_scale
