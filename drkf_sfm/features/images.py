"""Finding and reading images: the one place that decides what an image file is.

Images are read as 8-bit grayscale in COLMAP's raw frame: EXIF orientation is ignored, so
keypoints line up with the pixels pycolmap sees when it imports the same files.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import UserError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff")

_READ_FLAGS = cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION


class ImageReadError(UserError):
    """An image file that cannot be decoded (empty, truncated, not an image)."""

    def __init__(self, path: Path, reason: str):
        super().__init__(f"cannot read {path}: {reason}")
        self.path, self.reason = path, reason


def list_images(image_dir: Path) -> list[str]:
    """Image files under ``image_dir`` (recursive) as sorted relative POSIX paths.

    Extensions jpg/jpeg/png/tif/tiff in any case; hidden files and folders are skipped.
    """
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise UserError(f"image folder {image_dir} does not exist" if not image_dir.exists()
                        else f"{image_dir} is not a folder")
    names = []
    for p in image_dir.rglob("*"):
        rel = p.relative_to(image_dir)
        if any(part.startswith(".") for part in rel.parts):
            continue
        if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file():
            names.append(rel.as_posix())
    return sorted(names)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Scale a grayscale image of any depth to uint8.

    Deeper images are stretched linearly from 0 to their maximum: 10/12/14-bit sensor data
    stored in 16-bit TIFFs would otherwise be left nearly black.
    """
    if image.dtype == np.uint8:
        return image
    img = image.astype(np.float32)
    if np.issubdtype(image.dtype, np.floating):
        img = np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)
        lo = float(img.min())
        img = img - lo
    top = float(img.max())
    if top <= 0:
        return np.zeros(image.shape, np.uint8)
    return np.clip(np.rint(img * (255.0 / top)), 0, 255).astype(np.uint8)


def read_image(path: str | Path) -> np.ndarray:
    """Read ``path`` as a uint8 grayscale (H, W) array, EXIF orientation ignored.

    Handles 8/16-bit and float images, gray, RGB and RGBA. Raises ``ImageReadError`` with a
    one-line reason for missing, empty, corrupt or non-image files.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise ImageReadError(path, str(e.strerror or e)) from None
    if size == 0:
        raise ImageReadError(path, "empty file (0 bytes)")
    try:
        # imdecode on the raw bytes: works for any path encoding and never raises on bad data.
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise ImageReadError(path, str(e.strerror or e)) from None
    image = cv2.imdecode(data, _READ_FLAGS)
    if image is None or image.size == 0:
        raise ImageReadError(path, "not a decodable image (corrupt or unsupported)")
    if image.ndim == 3:  # some decoders ignore IMREAD_GRAYSCALE for exotic layouts
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code) if image.shape[2] in (3, 4) else image[..., 0]
    return np.ascontiguousarray(to_uint8(image))
