"""Images turned by any angle on an expanded canvas (nothing cut off), and the 3x3 map of their
pixels: the rotated benchmark splits and the 45-degree steps of a C8 steerer use the same one."""

from __future__ import annotations

import math

import cv2
import numpy as np



def rotation_on_canvas(width: int, height: int, angle_deg: float) -> tuple[np.ndarray, tuple[int, int]]:
    """3x3 rotation by ``angle_deg`` (counter-clockwise as displayed) about the image centre,
    translated onto a canvas just large enough to hold the whole rotated image.

    Returns the matrix and the canvas size (width, height).
    """
    a = math.radians(angle_deg)
    c, s = abs(math.cos(a)), abs(math.sin(a))
    # round before ceil so exact multiples of 90 degrees keep the (swapped) original size
    cw = int(math.ceil(round(width * c + height * s, 6)))
    ch = int(math.ceil(round(width * s + height * c, 6)))
    R = np.eye(3)
    R[:2] = cv2.getRotationMatrix2D(((width - 1) / 2, (height - 1) / 2), angle_deg, 1.0)
    R[0, 2] += (cw - width) / 2
    R[1, 2] += (ch - height) / 2
    return R, (cw, ch)


def rotate_image(img: np.ndarray, angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """``img`` rotated on an expanded canvas (nothing cut, black fill) and the 3x3 map old->new px."""
    R, size = rotation_on_canvas(img.shape[1], img.shape[0], angle_deg)
    out = cv2.warpAffine(img, R[:2], size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return out, R
