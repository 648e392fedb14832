"""The survey: every photo of a run with what its EXIF says, read once and passed to each stage.

Built at the start of ``reconstruct`` (``Survey.load``), it carries the names, pixel sizes,
focal priors and camera groups (``exif.camera_prior``) and the GPS fixes, in WGS84 and in the
local ENU frame of their median (``georef``); pairing, the COLMAP import, the pose priors and
geo-registration all read it instead of reading EXIF again with rules of their own.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import exif, georef

logger = logging.getLogger(__name__)

GPS = tuple[float, float, "float | None"]


@dataclass(frozen=True)
class Photo:
    """One photo: its name relative to the folder, its EXIF tags and GPS fix (alt may be None)."""

    name: str
    tags: dict = field(repr=False, hash=False, compare=False)
    gps: tuple | None


@dataclass(eq=False)  # identity: its caches are per object
class Survey:
    image_dir: Path
    photos: dict[str, Photo]

    @classmethod
    def load(cls, image_dir: str | Path, names: list[str]) -> "Survey":
        """Read the EXIF of ``names`` (relative to ``image_dir``) once."""
        image_dir = Path(image_dir)
        photos = {}
        for n in names:
            tags = exif.read_exif(image_dir / n)
            photos[n] = Photo(n, tags, exif.gps_from_tags(tags))
        return cls(image_dir, photos)

    @property
    def names(self) -> list[str]:
        return list(self.photos)

    def subset(self, names: list[str]) -> "Survey":
        """The same survey restricted to ``names`` (e.g. the photos that have features)."""
        return Survey(self.image_dir, {n: self.photos[n] for n in names})

    @property
    def gps(self) -> dict[str, GPS | None]:
        """WGS84 fix per photo (latitude, longitude deg, altitude m or None), None without one."""
        return {n: p.gps for n, p in self.photos.items()}

    @property
    def with_gps(self) -> list[str]:
        return [n for n, p in self.photos.items() if p.gps is not None]

    @functools.cached_property
    def origin(self) -> georef.LLA | None:
        """The local ENU origin: per-axis median of the fixes (None without GPS)."""
        return georef.enu_origin(self.gps)

    @functools.cached_property
    def enu(self) -> dict[str, np.ndarray]:
        """ENU position (m) of every photo with a fix; missing altitudes are filled by
        ``georef.fill_altitudes``, the one rule for them."""
        return georef.to_enu(self.gps, self.origin) if self.origin else {}

    def camera_priors(self, camera_model: str = "SIMPLE_RADIAL") -> dict[str, exif.CameraPrior]:
        """Focal prior and size of each photo COLMAP can read (others are left out, warned)."""
        return dict(self._priors(camera_model))

    @functools.lru_cache(maxsize=4)
    def _priors(self, camera_model: str) -> tuple[tuple[str, exif.CameraPrior], ...]:
        out = []
        for n, p in self.photos.items():
            try:
                out.append((n, exif.camera_prior(self.image_dir / n, camera_model, tags=p.tags)))
            except (ValueError, RuntimeError) as e:
                logger.warning("warning: skipping %s: COLMAP cannot read it (%s)", n,
                               str(e).splitlines()[0][:120])
        return tuple(out)
