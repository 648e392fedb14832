"""Finding and reading images: the one place that decides what an image file is.

Images are read as 8-bit grayscale in COLMAP's raw frame: EXIF orientation is ignored, so
keypoints line up with the pixels pycolmap sees when it imports the same files (pycolmap's
``import_images`` / ``infer_camera_from_image`` report the raw, unrotated width and height).

Large JPEGs are decoded at 1/2, 1/4 or 1/8 size inside libjpeg (``read_image_reduced``) when
that still leaves at least ``resize_max`` pixels on the long side, so a 12000x9000 frame never
exists at full resolution in memory.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import struct

import numpy as np

from ..errors import UserError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff")

_READ_FLAGS = cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION
# libjpeg's DCT-domain downscaling; IGNORE_ORIENTATION must be added to every one of them.
_REDUCED_FLAGS = {2: cv2.IMREAD_REDUCED_GRAYSCALE_2, 4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
                  8: cv2.IMREAD_REDUCED_GRAYSCALE_8}
# JPEG start-of-frame markers (SOF0..SOF15 without DHT, JPG and DAC), which hold the size.
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


class ImageReadError(UserError):
    """An image file that cannot be decoded (empty, truncated, not an image)."""

    def __init__(self, path: Path, reason: str):
        super().__init__(f"cannot read {path}: {reason}")
        self.path, self.reason = path, reason


def check_image_dir(image_dir: str | Path) -> Path:
    """``image_dir`` as a Path; ``UserError`` if it is missing or not a folder."""
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise UserError(f"the image folder {image_dir} does not exist" if not image_dir.exists()
                        else f"{image_dir} is not a folder")
    return image_dir


def list_images(image_dir: Path) -> list[str]:
    """Image files under ``image_dir`` (recursive) as sorted relative POSIX paths.

    Extensions jpg/jpeg/png/tif/tiff in any case; hidden files and folders are skipped.
    """
    image_dir = check_image_dir(image_dir)
    names = []
    for p in image_dir.rglob("*"):
        rel = p.relative_to(image_dir)
        if any(part.startswith(".") for part in rel.parts):
            continue
        if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file():
            names.append(rel.as_posix())
    return sorted(names)


def image_names(image_dir: str | Path) -> list[str]:
    """``list_images`` of a folder that must hold at least one image (``UserError`` if not)."""
    names = list_images(Path(image_dir))
    if not names:
        raise UserError(f"no images (jpg, png, tif) in {image_dir}")
    return names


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


def jpeg_size(data: bytes | np.ndarray) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame header (raw frame), without decoding.

    None if ``data`` is not a JPEG or the header is damaged.
    """
    buf = memoryview(data).cast("B")  # no copy of a multi-MB file
    if len(buf) < 2 or buf[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= len(buf):
        if buf[i] != 0xFF:
            return None
        marker = buf[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length field
            i += 2
            continue
        (length,) = struct.unpack_from(">H", buf, i + 2)
        if marker in _SOF_MARKERS:
            if i + 9 > len(buf):
                return None
            h, w = struct.unpack_from(">HH", buf, i + 5)
            return (w, h) if w > 0 and h > 0 else None
        if marker in (0xD9, 0xDA) or length < 2:
            return None
        i += 2 + length
    return None


def _is_truncated_jpeg(data: np.ndarray) -> bool:
    """A JPEG whose end-of-image marker is missing (copy cut short, card pulled out)."""
    tail = data[-4096:].tobytes().rstrip(b"\0")  # some writers pad after EOI
    return jpeg_size(data) is not None and not tail.endswith(b"\xff\xd9")


def _read_bytes(path: Path) -> np.ndarray:
    try:
        size = path.stat().st_size
    except OSError as e:
        raise ImageReadError(path, str(e.strerror or e)) from None
    if path.is_dir():
        raise ImageReadError(path, "is a folder")
    if size == 0:
        raise ImageReadError(path, "empty file (0 bytes)")
    try:
        # imdecode on the raw bytes: works for any path encoding and never raises on bad data.
        return np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise ImageReadError(path, str(e.strerror or e)) from None


def _decode(path: Path, data: np.ndarray, flags: int) -> np.ndarray:
    image = cv2.imdecode(data, flags)
    if image is None or image.size == 0:
        if _is_truncated_jpeg(data):
            raise ImageReadError(path, "truncated JPEG (no end-of-image marker)")
        raise ImageReadError(path, "not a decodable image (corrupt or unsupported)")
    if image.ndim == 3:  # some decoders ignore IMREAD_GRAYSCALE for exotic layouts
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code) if image.shape[2] in (3, 4) else image[..., 0]
    return np.ascontiguousarray(to_uint8(image))


def read_image(path: str | Path) -> np.ndarray:
    """Read ``path`` as a uint8 grayscale (H, W) array, EXIF orientation ignored.

    Handles 8/16-bit and float images, gray, RGB and RGBA. Raises ``ImageReadError`` with a
    one-line reason for missing, empty, truncated, corrupt or non-image files.
    """
    path = Path(path)
    return _decode(path, _read_bytes(path), _READ_FLAGS)


def reduction_factor(size: tuple[int, int], resize_max: int | None) -> int:
    """The largest libjpeg reduction (1, 2, 4 or 8) that keeps the long side >= ``resize_max``.

    Only factors that divide both sides are used: the reduced image then covers exactly the
    original pixel grid, so the keypoint map back to original pixels stays exact.
    """
    if not resize_max:
        return 1
    w, h = size
    for r in (8, 4, 2):
        if max(w, h) // r >= resize_max and w % r == 0 and h % r == 0:
            return r
    return 1


def read_image_reduced(path: str | Path, resize_max: int | None
                       ) -> tuple[np.ndarray, tuple[int, int]]:
    """Read ``path`` like ``read_image``, JPEGs already shrunk towards ``resize_max``.

    Returns the uint8 (H', W') image and the original (width, height). For a JPEG much larger
    than ``resize_max`` libjpeg decodes at 1/2, 1/4 or 1/8 size (``reduction_factor``), so the
    peak memory is that of the reduced image, not of the full frame; the caller still resizes
    the result to exactly ``resize_max``. Other formats are decoded in full.
    """
    path = Path(path)
    data = _read_bytes(path)
    size = jpeg_size(data)
    r = reduction_factor(size, resize_max) if size else 1
    if r == 1:
        image = _decode(path, data, _READ_FLAGS)
        return image, (image.shape[1], image.shape[0])
    image = _decode(path, data, _REDUCED_FLAGS[r] | cv2.IMREAD_IGNORE_ORIENTATION)
    if image.shape != (size[1] // r, size[0] // r):  # header and decoder disagree: play safe
        image = _decode(path, data, _READ_FLAGS)
        return image, (image.shape[1], image.shape[0])
    return image, size
