"""Coordinate frames of the exports: the model's local ENU frame <-> WGS84 <-> a map CRS.

The model in ``OUT/sparse/0`` is in the local East-North-Up frame of ``sfm.georef`` (origin in
report.json, WGS84 ellipsoid). ENU <-> ECEF is a fixed rotation and offset (done here in numpy,
exactly); ECEF <-> geodetic and geodetic -> map CRS go through pyproj (PROJ), the standard
that PDAL, QGIS and CloudCompare use themselves, so the numbers we write are the ones they
would compute.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pyproj

from ..errors import UserError

LLA = tuple[float, float, float]

# WGS84 geographic 3D (lat, lon, ellipsoidal height) and WGS84 geocentric (ECEF).
WGS84_3D = pyproj.CRS.from_epsg(4979)
WGS84_ECEF = pyproj.CRS.from_epsg(4978)


def utm_epsg(lat: float, lon: float) -> int:
    """EPSG code of the WGS84 / UTM zone holding (lat, lon), with the Norway/Svalbard zones."""
    if not (-80.0 <= lat <= 84.0):
        raise UserError(f"latitude {lat:.4f} is outside UTM (80 S to 84 N); pass --crs")
    zone = int((lon + 180.0) // 6.0) % 60 + 1
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        zone = 32  # south-west Norway
    elif 72.0 <= lat < 84.0 and 0.0 <= lon < 42.0:  # Svalbard: zones 31, 33, 35, 37
        zone = 31 if lon < 9.0 else 33 if lon < 21.0 else 35 if lon < 33.0 else 37
    return (32600 if lat >= 0 else 32700) + zone


def parse_crs(text: str) -> pyproj.CRS:
    """A user's ``--crs`` (``EPSG:32614``, ``32614``, a WKT or PROJ string) as a pyproj CRS."""
    text = text.strip()
    if text.isdigit():
        text = f"EPSG:{text}"
    try:
        crs = pyproj.CRS.from_user_input(text)
    except pyproj.exceptions.CRSError as e:
        raise UserError(f"--crs {text!r} is not a coordinate reference system pyproj knows: "
                        f"{e}") from None
    if not (crs.is_projected or crs.is_geographic):
        raise UserError(f"--crs {text!r} ({crs.name}) is neither projected nor geographic; "
                        "use a map CRS such as a UTM zone (EPSG:326xx / 327xx)")
    return crs


def _enu_rotation(lat: float, lon: float) -> np.ndarray:
    """Rows: the east, north and up unit vectors at (lat, lon) in ECEF."""
    p, l = np.radians(lat), np.radians(lon)
    sp, cp, sl, cl = np.sin(p), np.cos(p), np.sin(l), np.cos(l)
    return np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])


@dataclass(frozen=True)
class Frame:
    """The model's ENU frame (origin on WGS84) and the map CRS that exports are written in."""

    origin: LLA                     # lat, lon (degrees), ellipsoidal height (m)
    crs: pyproj.CRS

    @classmethod
    def for_origin(cls, origin: LLA, crs: str | pyproj.CRS | None = None) -> "Frame":
        """``crs`` None: the WGS84 / UTM zone of the origin."""
        if crs is None:
            crs = pyproj.CRS.from_epsg(utm_epsg(origin[0], origin[1]))
        elif isinstance(crs, str):
            crs = parse_crs(crs)
        return cls((float(origin[0]), float(origin[1]), float(origin[2])), crs)

    @property
    def crs_name(self) -> str:
        """``EPSG:32614`` when the CRS has a code, else its name."""
        code = self.crs.to_epsg()
        return f"EPSG:{code}" if code else self.crs.name

    @cached_property
    def _to_ecef(self) -> pyproj.Transformer:
        return pyproj.Transformer.from_crs(WGS84_3D, WGS84_ECEF, always_xy=True)

    @cached_property
    def _to_map(self) -> pyproj.Transformer:
        return pyproj.Transformer.from_crs(WGS84_3D, self.crs, always_xy=True)

    @cached_property
    def _origin_ecef(self) -> np.ndarray:
        lat, lon, h = self.origin
        return np.array(self._to_ecef.transform(lon, lat, h), dtype=np.float64)

    @property
    def horizontal_unit(self) -> str:
        """Name of the map CRS's first axis unit (``metre``, ``US survey foot``, ``degree``)."""
        return self.crs.axis_info[0].unit_name

    @property
    def metres_per_unit(self) -> float:
        """Size of one horizontal unit in metres (1 for geographic CRSs: z stays metres)."""
        return 1.0 if self.crs.is_geographic else float(self.crs.axis_info[0].unit_conversion_factor)

    def enu_to_lla(self, enu: np.ndarray) -> np.ndarray:
        """(N, 3) ENU metres -> (N, 3) lat, lon (degrees), WGS84 ellipsoidal height (m)."""
        enu = np.atleast_2d(np.asarray(enu, dtype=np.float64))
        ecef = self._origin_ecef + enu @ _enu_rotation(*self.origin[:2])
        lon, lat, h = self._to_ecef.transform(*ecef.T, direction="INVERSE")
        return np.column_stack([lat, lon, h])

    def lla_to_enu(self, lla: np.ndarray) -> np.ndarray:
        """(N, 3) lat, lon, height -> (N, 3) ENU metres."""
        lla = np.atleast_2d(np.asarray(lla, dtype=np.float64))
        ecef = np.column_stack(self._to_ecef.transform(lla[:, 1], lla[:, 0], lla[:, 2]))
        return (ecef - self._origin_ecef) @ _enu_rotation(*self.origin[:2]).T

    def lla_to_map(self, lla: np.ndarray) -> np.ndarray:
        """(N, 3) lat, lon, height -> (N, 3) map x (east / lon), y (north / lat), z.

        z is the ellipsoidal height in the map CRS's horizontal unit (metres for UTM), so a
        point cloud in feet is not stretched vertically by a factor 3.28.
        """
        lla = np.atleast_2d(np.asarray(lla, dtype=np.float64))
        x, y = self._to_map.transform(lla[:, 1], lla[:, 0])
        xyz = np.column_stack([x, y, lla[:, 2] / self.metres_per_unit])
        if not np.all(np.isfinite(xyz)):
            raise UserError(f"the survey lies outside the area of {self.crs_name} "
                            f"({self.crs.name}); choose another --crs")
        return xyz

    def map_to_lla(self, xyz: np.ndarray) -> np.ndarray:
        """Inverse of ``lla_to_map``."""
        xyz = np.atleast_2d(np.asarray(xyz, dtype=np.float64))
        lon, lat = self._to_map.transform(xyz[:, 0], xyz[:, 1], direction="INVERSE")
        return np.column_stack([lat, lon, xyz[:, 2] * self.metres_per_unit])

    def enu_to_map(self, enu: np.ndarray) -> np.ndarray:
        """(N, 3) ENU metres -> (N, 3) map CRS coordinates."""
        return self.lla_to_map(self.enu_to_lla(enu))


def horizontal_distance_m(a: LLA | np.ndarray, b: LLA | np.ndarray) -> float:
    """Geodesic distance in metres between two (lat, lon, ...) positions on WGS84."""
    _, _, d = pyproj.Geod(ellps="WGS84").inv(a[1], a[0], b[1], b[0])
    return float(d)
