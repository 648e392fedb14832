"""Camera and lawn-mower flight plan of a simulated survey (COLMAP conventions).

Poses are world-to-camera, x_cam = R x_world + t, in a local ENU frame (x east, y north, z up);
the camera looks along +z with x right and y down in the image. In nadir flight the image's
long side runs across track and its top points along the heading, as on most survey drones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import UserError

CAMERA_MODELS = {"pinhole": "PINHOLE", "opencv": "OPENCV"}
# mild barrel distortion of a small drone lens (k1, k2, p1, p2)
OPENCV_DISTORTION = (-0.06, 0.012, 0.0004, -0.0003)


@dataclass(frozen=True)
class Camera:
    """One intrinsic camera shared by every photo."""

    model: str          # COLMAP name: PINHOLE or OPENCV
    width: int
    height: int
    params: tuple       # COLMAP parameter order

    @classmethod
    def make(cls, kind: str, width: int, height: int, hfov_deg: float,
             k1: float | None = None) -> "Camera":
        """``k1``: the OPENCV lens's radial term instead of the mild default (a wide lens:
        about -0.2 to -0.3)."""
        if kind not in CAMERA_MODELS:
            raise UserError(f"camera must be one of {', '.join(CAMERA_MODELS)}, not {kind!r}")
        if not 10 <= hfov_deg <= 120:
            raise UserError(f"horizontal field of view must be 10-120 deg, not {hfov_deg}")
        f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
        params = (f, f, width / 2, height / 2)
        if kind == "opencv":
            params += OPENCV_DISTORTION if k1 is None else (k1, -0.2 * k1 * k1, 0.0, 0.0)
        return cls(CAMERA_MODELS[kind], int(width), int(height), tuple(float(p) for p in params))

    @property
    def focal(self) -> float:
        return self.params[0]

    @property
    def K(self) -> np.ndarray:
        fx, fy, cx, cy = self.params[:4]
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])

    def pycolmap(self):
        import pycolmap

        return pycolmap.Camera(model=self.model, width=self.width, height=self.height,
                               params=list(self.params))

    def pixel_rays(self, step: int = 1) -> np.ndarray:
        """Unit rays (Hc, Wc, 3) in the camera frame through the centres of pixels 0, step,
        2 step ... up to the first one past the last pixel (COLMAP: the top-left pixel's
        centre is (0.5, 0.5)); undistorted by pycolmap itself."""
        cols = np.arange(-(-(self.width - 1) // step) + 1) * step + 0.5
        rows = np.arange(-(-(self.height - 1) // step) + 1) * step + 0.5
        u, v = np.meshgrid(cols, rows)
        xy = self.pycolmap().cam_from_img(np.stack([u.ravel(), v.ravel()], 1).astype(np.float64))
        rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return rays.reshape(len(rows), len(cols), 3)

    def to_json(self) -> dict:
        return {"model": self.model, "width": self.width, "height": self.height,
                "params": list(self.params), "K": self.K.tolist()}


def rotation(heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """World-to-camera R for a camera flying on ``heading_deg`` (clockwise from north).

    ``pitch_deg`` tilts the view forward from nadir (oblique), ``roll_deg`` sideways.
    """
    h = np.radians(heading_deg)
    fwd = np.array([np.sin(h), np.cos(h), 0.0])
    right = np.array([np.cos(h), -np.sin(h), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    # nadir: image x = right, image y (down the image) = backwards, optical axis = down
    base = np.stack([right, -fwd, down])
    p, r = np.radians(pitch_deg), np.radians(roll_deg)
    # tilt about the camera x axis (forward look), then about the camera y axis (roll)
    rx = np.array([[1, 0, 0], [0, np.cos(p), np.sin(p)], [0, -np.sin(p), np.cos(p)]])
    ry = np.array([[np.cos(r), 0, -np.sin(r)], [0, 1, 0], [np.sin(r), 0, np.cos(r)]])
    return ry @ rx @ base


@dataclass(frozen=True)
class Plan:
    centres: np.ndarray   # (N, 3) ENU metres (true positions)
    R: np.ndarray         # (N, 3, 3) world-to-camera
    strip: np.ndarray     # (N,) strip index of each photo


def lawnmower(n: int, camera: Camera, altitude: float, overlap: float, sidelap: float,
              heading_deg: float, rng: np.random.Generator, yaw_jitter_deg: float = 0.0,
              tilt_jitter_deg: float = 0.0, oblique_deg: float = 0.0,
              altitude_jitter_m: float = 0.0) -> Plan:
    """``n`` photos on parallel strips over a roughly square area centred on the origin.

    Strips run along ``heading_deg`` and alternate direction (serpentine); spacing along a
    strip is (1 - overlap) of the footprint's along-track side, between strips (1 - sidelap)
    of its across-track side, both for flat ground ``altitude`` below.
    """
    if n < 2:
        raise UserError(f"a survey needs at least 2 photos, not {n}")
    for name, v in (("overlap", overlap), ("sidelap", sidelap)):
        if not 0.0 <= v < 0.98:
            raise UserError(f"{name} must be in [0, 0.98), not {v}")
    if altitude <= 0:
        raise UserError(f"altitude must be positive, not {altitude}")
    if not 0 <= oblique_deg <= 50:
        raise UserError(f"oblique angle must be 0-50 deg, not {oblique_deg}")
    along = (1 - overlap) * altitude * camera.height / camera.focal
    across = (1 - sidelap) * altitude * camera.width / camera.focal
    strips = max(1, int(round(np.sqrt(n * along / across))))
    per = -(-n // strips)
    h = np.radians(heading_deg)
    fwd, right = np.array([np.sin(h), np.cos(h)]), np.array([np.cos(h), -np.sin(h)])
    centres, rots, strip_of = [], [], []
    for i in range(n):
        s, k = divmod(i, per)
        forward = s % 2 == 0
        k_pos = k if forward else per - 1 - k
        xy = (k_pos - (per - 1) / 2) * along * fwd + (s - (strips - 1) / 2) * across * right
        z = altitude + altitude_jitter_m * rng.standard_normal()
        heading = heading_deg + (0.0 if forward else 180.0) + yaw_jitter_deg * rng.standard_normal()
        pitch = oblique_deg + tilt_jitter_deg * rng.standard_normal()
        roll = tilt_jitter_deg * rng.standard_normal()
        centres.append((xy[0], xy[1], z))
        rots.append(rotation(heading, pitch, roll))
        strip_of.append(s)
    return Plan(np.array(centres), np.array(rots), np.array(strip_of))
