"""Render a simulated drone survey: JPEGs with EXIF GPS and focal, plus ``truth.json``.

``simulate(SimConf(photos=500), "OUT")`` writes ``OUT/images/img_00000.jpg ...`` and
``OUT/truth.json`` (see ``truth``). Rendering is vectorised per photo: the pixel rays are
computed once for the camera, rotated per photo, intersected with the height field by a
fixed-point iteration, and coloured by one ``cv2.remap`` per texture layer. Every random draw
comes from the seed (per photo from ``(seed, index)``), so a survey is reproducible byte for
byte and a re-run skips the photos already written.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..atomic import write_json
from ..errors import UserError
from ..grid import interp_matrix
from ..sfm import georef
from . import exif_writer
from .flight import Camera, Plan, lawnmower
from .ground import NAMED_TEXTURES, GroundTexture, Terrain, photo_tiles
from .truth import TRUTH_FILE, Truth

logger = logging.getLogger(__name__)

SENSOR_WIDTH_MM = 6.17          # a 1/2.3" sensor: sets focal mm and focal-plane resolution
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
# Surveys whose photos may texture the ground; never the evaluation survey (caliterra).
DEFAULT_TEXTURE_SURVEYS = ("seneca", "lewis")
TEXTURE_PHOTOS = 48             # photos sampled for the tile bank
TILES = 192
GRID = 8                        # ray-casting grid step in pixels (see Scene.ground_points)


@dataclass
class SimConf:
    """Every setting of ``drkf-sfm simulate-survey``."""

    photos: int = 100
    width: int = 640
    height: int = 480
    altitude: float = 100.0         # metres above the mean ground
    overlap: float = 0.75
    sidelap: float = 0.65
    heading: float = 0.0            # strip direction, degrees clockwise from north
    yaw_jitter: float = 0.0         # std, degrees
    tilt_jitter: float = 0.5        # std of pitch and roll, degrees (gimbal wobble)
    oblique: float = 0.0            # forward tilt from nadir, degrees
    camera: str = "pinhole"         # pinhole | opencv
    hfov: float = 64.0              # horizontal field of view, degrees
    relief: float | None = None     # terrain relief (m); default 6 % of the altitude
    texture: str | None = None      # image, folder, or a name of NAMED_TEXTURES; default: shared surveys
    gps_noise: tuple[float, float] = (1.0, 2.0)  # EXIF GPS error std (m): horizontal, vertical
    # What breaks real surveys (docs/robustness.md, "Hard surveys"):
    rolling_shutter: float = 0.0    # sensor readout time (s), top row first; 0: global shutter
    speed: float = 10.0             # flying speed along the strip (m/s), for the readout skew
    k1: float | None = None         # radial distortion of an OPENCV lens (default: mild)
    gps_altitude_drift: float = 0.0  # EXIF altitude error growing linearly over the flight (m)
    wrong_gps: int = 0              # photos whose EXIF GPS is 80-150 m off (a glitch)
    # photos in groups of 2-4 consecutive shots of a longer flight, this many shots skipped
    # between groups (0: every shot), so neighbouring groups overlap only partly
    groups: int = 0
    origin: tuple[float, float, float] = (42.6800, -76.9300, 250.0)  # lat, lon, alt of ENU 0
    seed: int = 0
    jpeg_quality: int = 92

    def check(self) -> None:
        if not 2 <= self.photos <= 1_000_000:
            raise UserError(f"--photos must be 2 to 1000000, not {self.photos}")
        if self.width < 32 or self.height < 32:
            raise UserError(f"photo size must be at least 32x32, not {self.width}x{self.height}")
        if not 1 <= self.jpeg_quality <= 100:
            raise UserError(f"JPEG quality must be 1-100, not {self.jpeg_quality}")
        if not 0 <= self.rolling_shutter <= 0.2:
            raise UserError(f"rolling-shutter readout must be 0-0.2 s, not {self.rolling_shutter}")
        if not 0 <= self.groups <= 50:
            raise UserError(f"--groups (shots skipped between groups) must be 0-50, not {self.groups}")
        if not 0 <= self.wrong_gps <= self.photos:
            raise UserError(f"--wrong-gps must be 0 to the number of photos, not {self.wrong_gps}")
        if self.k1 is not None and (self.camera != "opencv" or not -0.5 <= self.k1 <= 0.5):
            raise UserError("--k1 needs --camera opencv and a value in [-0.5, 0.5]")
        if self.k1 is not None and self.k1 < 0:
            # barrel distortion folds back beyond r^2 = -1 / (3 k1): the corners must stay inside
            corner = np.hypot(1.0, self.height / self.width) * np.tan(np.radians(self.hfov) / 2)
            r = np.sqrt(-1 / (3 * self.k1))  # where r (1 + k1 r^2) peaks (k2 is small)
            if corner > r * (1 + self.k1 * r * r - 0.2 * self.k1 ** 2 * r ** 4):
                raise UserError(f"k1 {self.k1} folds the lens back before the corners at "
                                f"{self.hfov:g} deg: use a weaker k1 (e.g. -0.08 at 84 deg)")


def find_shared_surveys() -> list[Path]:
    """Image folders of the default texture surveys in the nearest ``shared/datasets``."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        base = parent / "shared" / "datasets"
        if base.is_dir():
            return [base / s / "images" for s in DEFAULT_TEXTURE_SURVEYS
                    if (base / s / "images").is_dir()]
    return []


def texture_sources(texture: str | None) -> list[Path]:
    """The photos to cut texture tiles from ([] = a named texture (``NAMED_TEXTURES``), or
    no shared surveys on this machine)."""
    if texture in NAMED_TEXTURES:
        return []
    if texture is None:
        folders = find_shared_surveys()
    else:
        p = Path(texture)
        if "caliterra" in (s.lower() for s in p.resolve().parts):
            raise UserError("caliterra is the evaluation survey: its photos must not texture "
                            "simulated surveys (they would leak into training pairs)")
        if p.is_file():
            return [p]
        if not p.is_dir():
            raise UserError(f"texture {p} is neither an image nor a folder")
        folders = [p]
    photos = sorted(f for d in folders for f in d.rglob("*")
                    if f.suffix.lower() in IMAGE_EXTENSIONS)
    if texture is not None and not photos:
        raise UserError(f"no images in the texture folder {texture}")
    if len(photos) > TEXTURE_PHOTOS:  # evenly spread over the surveys, deterministic
        photos = [photos[i] for i in np.linspace(0, len(photos) - 1, TEXTURE_PHOTOS).astype(int)]
    return photos


def flight_shots(photos: int, skip: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of the ``photos`` shots kept of a flight: all of them (``skip`` 0), or groups
    of 2-4 consecutive shots with ``skip`` shots left out between groups."""
    if skip == 0:
        return np.arange(photos)
    keep, i = [], 0
    while len(keep) < photos:
        size = int(rng.integers(2, 5))
        keep.extend(range(i, i + size))
        i += size + skip
    return np.array(keep[:photos])


class Scene:
    """Terrain, texture, camera and flight plan of one survey, all from the conf."""

    def __init__(self, conf: SimConf):
        conf.check()
        self.conf = conf
        rng = np.random.default_rng(conf.seed)
        self.camera = Camera.make(conf.camera, conf.width, conf.height, conf.hfov, conf.k1)
        gsd = conf.altitude / self.camera.focal
        relief = 0.06 * conf.altitude if conf.relief is None else conf.relief
        self.terrain = Terrain.random(rng, relief, scale_m=1.5 * conf.altitude)
        sources = texture_sources(conf.texture)
        tex_rng = np.random.default_rng([conf.seed, 1])
        if sources:
            tiles = photo_tiles(sources, tex_rng, TILES)
            self.texture_source = [str(p) for p in sources[:3]] + (["..."] if len(sources) > 3 else [])
        else:
            named = conf.texture if conf.texture in NAMED_TEXTURES else "procedural"
            tiles = NAMED_TEXTURES[named](tex_rng, 64)
            self.texture_source = [named]
        # a texel slightly finer than a photo pixel: no visible magnification blur
        self.texture = GroundTexture(tiles, cell_m=0.8 * 256 * gsd, seed=conf.seed)
        keep = flight_shots(conf.photos, conf.groups, np.random.default_rng([conf.seed, 3]))
        plan = lawnmower(
            keep[-1] + 1, self.camera, conf.altitude, conf.overlap, conf.sidelap, conf.heading,
            np.random.default_rng([conf.seed, 2]), yaw_jitter_deg=conf.yaw_jitter,
            tilt_jitter_deg=conf.tilt_jitter, oblique_deg=conf.oblique)
        self.plan: Plan = Plan(plan.centres[keep], plan.R[keep], plan.strip[keep])
        self._rays: np.ndarray | None = None

    @property
    def rays(self) -> np.ndarray:
        """Camera-frame rays (Hc * Wc, 3) on the coarse render grid."""
        if self._rays is None:
            self._rays = self.camera.pixel_rays(step=GRID).reshape(-1, 3)
            h, w = self.camera.height, self.camera.width
            # exact bilinear upsampling of the coarse grid as two small dense matrices
            self._up = (interp_matrix(h, GRID), interp_matrix(w, GRID))
        return self._rays

    def ground_points(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """World x, y (H, W) seen by every pixel centre of photo ``i`` (NaN: sky).

        The ray / height-field intersection runs on a grid of every GRID-th pixel and is
        bilinearly interpolated in between: the map from pixels to ground is smooth (relief of
        ~100 m wavelength), so the interpolation error is ~0.01 px for a 64x cost saving.
        """
        rays = self.rays
        world = rays @ self.plan.R[i]  # rows: R^T d, camera rays in ENU
        p = self.terrain.intersect(self.plan.centres[i], world)
        rows, cols = self._up
        hc, wc = rows.shape[1], cols.shape[1]
        c = self.plan.centres[i]
        sky = ~np.isfinite(p[:, 0])
        p[sky] = c  # a 0 * NaN in the matrix product would spread over whole rows

        def up(values: np.ndarray) -> np.ndarray:
            return rows @ values.reshape(hc, wc).astype(np.float32) @ cols.T

        # interpolate offsets from the camera: small numbers, which float32 holds finely
        x = up(p[:, 0] - c[0]).astype(np.float64) + c[0]
        y = up(p[:, 1] - c[1]).astype(np.float64) + c[1]
        if self.conf.rolling_shutter > 0:
            # row r is exposed at t_r (0 at the middle row, the pose in truth.json), when the
            # camera has moved v t_r along its strip: the ground it sees moves with it (exact
            # for flat ground; the relief's parallax change is second order)
            h = x.shape[0]
            t_r = ((np.arange(h) + 0.5) / h - 0.5) * self.conf.rolling_shutter
            v = self.velocities[i]
            x += (v[0] * t_r)[:, None]
            y += (v[1] * t_r)[:, None]
        shade = up(self.terrain.shading(p[:, 0], p[:, 1]))
        if sky.any():
            lost = up(sky.astype(np.float32)) > 0
            x[lost] = np.nan
            y[lost] = np.nan
        return x, y, shade

    @property
    def velocities(self) -> np.ndarray:
        """(N, 2) horizontal velocity (m/s) of each photo: ``speed`` along its strip, in the
        direction the strip is flown (from the photo to the next of its strip)."""
        if getattr(self, "_vel", None) is None:
            c, strip = self.plan.centres[:, :2], self.plan.strip
            vel = np.zeros_like(c)
            for i in range(len(c)):
                same = np.flatnonzero(strip == strip[i])
                k = int(np.searchsorted(same, i))
                a, b = (same[k], same[k + 1]) if k + 1 < len(same) else (same[k - 1], same[k]) \
                    if len(same) > 1 else (i, i)
                d = c[b] - c[a]
                n = np.linalg.norm(d)
                vel[i] = self.conf.speed * d / n if n > 0 else 0.0
            self._vel = vel
        return self._vel

    def render(self, i: int) -> np.ndarray:
        """Photo ``i`` as BGR uint8 (H, W, 3), before JPEG compression."""
        x, y, shade = self.ground_points(i)
        sky = ~np.isfinite(x)
        if sky.any():
            x, y = np.where(sky, 0, x), np.where(sky, 0, y)
        colour = self.texture.sample(x, y)
        colour *= shade[..., None]
        colour += np.random.default_rng([self.conf.seed, 3, i]).standard_normal(
            x.shape + (1,), np.float32) * np.float32(2.0)
        colour[sky] = (235, 215, 190)
        return np.clip(colour, 0, 255).astype(np.uint8)

    def gps(self) -> np.ndarray:
        """(N, 3) lat, lon, alt the EXIF reports: the truth plus GPS noise."""
        rng = np.random.default_rng([self.conf.seed, 4])
        sh, sv = self.conf.gps_noise
        noisy = self.plan.centres + rng.standard_normal(self.plan.centres.shape) * [sh, sh, sv]
        n = len(noisy)
        noisy[:, 2] += self.conf.gps_altitude_drift * np.arange(n) / max(1, n - 1)
        for i in self.wrong_gps_photos():
            angle = rng.uniform(0, 2 * np.pi)
            noisy[i, :2] += rng.uniform(80, 150) * np.array([np.cos(angle), np.sin(angle)])
        return georef.enu_to_lla(noisy, self.conf.origin)

    def capture_times(self) -> np.ndarray:
        """(N,) seconds after the first photo: the flight from photo to photo at ``speed``."""
        steps = np.linalg.norm(np.diff(self.plan.centres, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps / self.conf.speed)])

    def wrong_gps_photos(self) -> list[int]:
        """The photos given a GPS glitch: spread over the flight, never the first or last."""
        k = self.conf.wrong_gps
        if k == 0:
            return []
        return sorted({int(v) for v in np.linspace(1, self.conf.photos - 2, k + 2)[1:-1].round()})

    def names(self) -> list[str]:
        digits = max(5, len(str(self.conf.photos - 1)))
        return [f"img_{i:0{digits}d}.jpg" for i in range(self.conf.photos)]

    def truth_json(self) -> dict:
        plan, names = self.plan, self.names()
        wrong = set(self.wrong_gps_photos())
        lla_true = georef.enu_to_lla(plan.centres, self.conf.origin)
        gps, times = self.gps(), self.capture_times()
        t = -np.einsum("nij,nj->ni", plan.R, plan.centres)
        conf = dataclasses.asdict(self.conf)
        return {"format": 1, "frame": georef.CRS_DESCRIPTION, "origin": list(self.conf.origin),
                "camera": self.camera.to_json(), "altitude_m": self.conf.altitude,
                "ground_sample_distance_m": self.conf.altitude / self.camera.focal,
                "terrain": self.terrain.to_json(), "texture": self.texture_source, "conf": conf,
                "images": [{"name": n, "R": plan.R[i].tolist(), "t": t[i].tolist(),
                            "centre_enu": plan.centres[i].tolist(),
                            "centre_wgs84": lla_true[i].tolist(), "gps": gps[i].tolist(),
                            "strip": int(plan.strip[i]), "wrong_gps": i in wrong,
                            "time_s": float(times[i])}
                           for i, n in enumerate(names)]}

    def jpeg(self, i: int, gps: np.ndarray) -> bytes:
        ok, buf = cv2.imencode(".jpg", self.render(i), [cv2.IMWRITE_JPEG_QUALITY,
                                                         self.conf.jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        pitch_mm = SENSOR_WIDTH_MM / self.camera.width
        app1 = exif_writer.exif_app1(
            "drkf-sim", f"SIM-{self.camera.model}", self.camera.width, self.camera.height,
            focal_mm=self.camera.focal * pitch_mm, focal_plane_res_per_cm=10.0 / pitch_mm,
            lat=float(gps[0]), lon=float(gps[1]), alt=float(gps[2]),
            time_s=float(self.capture_times()[i]))
        return exif_writer.insert_app1(buf.tobytes(), app1)


def simulate(conf: SimConf, output: str | Path, progress: bool = True) -> Truth:
    """Write the survey of ``conf`` to ``output`` (``images/`` and ``truth.json``).

    A folder holding a survey made with another conf is refused; one made with the same conf
    is completed (photos already there are kept: they would come out identical).
    """
    out = Path(output)
    images = out / "images"
    scene = Scene(conf)
    truth = scene.truth_json()
    old = out / TRUTH_FILE
    if old.is_file():
        import json

        try:
            before = json.loads(old.read_text()).get("conf")
        except ValueError:
            before = None
        if before != json.loads(json.dumps(truth["conf"])):
            raise UserError(f"{out} holds a simulated survey with other settings; choose "
                            "another folder or delete it")
    try:
        images.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create {images}: {e.strerror}") from None
    write_json(old, truth)  # first: a resumed run checks its conf against it
    gps = scene.gps()
    names = scene.names()
    todo = [i for i, n in enumerate(names) if not (images / n).is_file()]
    for i in tqdm(todo, desc="simulate survey", unit="photo", disable=not progress):
        data = scene.jpeg(i, gps[i])
        tmp = images / f".{names[i]}.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, images / names[i])  # never a half-written photo under its name
    logger.info("%d photos (%d rendered) -> %s", len(names), len(todo), images)
    return Truth.load(old)
