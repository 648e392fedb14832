"""The cameras as GeoJSON (RFC 7946): one point feature per photo, registered or not.

Coordinates are WGS84 longitude, latitude and ellipsoidal height in metres (the RFC's frame).
The point is the reconstructed camera centre when the photo is registered in a geo-registered
model, else its EXIF GPS position, else the feature has no geometry (``null``), so that every
photo is listed with what became of it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .. import atomic
from .survey import Photo, Survey

NAME = "cameras.geojson"


def _r(v: float | None, nd: int) -> float | None:
    return None if v is None else round(float(v), nd)


def position(p: Photo) -> tuple[str | None, tuple[float, float, float] | None]:
    """(source, (lat, lon, height)) of the point shown for a photo: camera, gps or none."""
    if p.centre_lla is not None:
        return "camera", p.centre_lla
    if p.gps is not None:
        return "gps", p.gps
    return None, None


def properties(p: Photo, survey: Survey) -> dict[str, Any]:
    """The per-photo fields shared by the GeoJSON and KML exports."""
    source, _ = position(p)
    props: dict[str, Any] = {
        "name": p.name, "registered": p.registered, "why": p.why or None,
        "position_source": source,
        "camera_lat": None, "camera_lon": None, "camera_height_m": None,
        "gps_lat": None, "gps_lon": None, "gps_alt_m": None,
        "residual_horizontal_m": _r(p.residual_h, 3), "residual_vertical_m": _r(p.residual_v, 3),
        "keypoints": p.keypoints, "verified_pairs": p.verified_pairs,
        "verified_matches": p.verified_matches, "observations": p.observations,
    }
    if p.centre_lla is not None:
        props.update(camera_lat=_r(p.centre_lla[0], 9), camera_lon=_r(p.centre_lla[1], 9),
                     camera_height_m=_r(p.centre_lla[2], 3))
    if p.gps is not None:
        props.update(gps_lat=_r(p.gps[0], 9), gps_lon=_r(p.gps[1], 9),
                     gps_alt_m=_r(p.gps[2], 3) if p.gps_alt_known else None)
    if p.centre_enu is not None:
        props["enu_m"] = [round(float(v), 4) for v in p.centre_enu]
        if survey.frame is not None:
            props["map_xyz"] = [round(float(v), 4)
                                for v in survey.frame.enu_to_map(p.centre_enu)[0]]
    return props


def build(survey: Survey) -> dict[str, Any]:
    """The FeatureCollection as a dict."""
    features = []
    for p in survey.photos:
        _, lla = position(p)
        geometry = None if lla is None else {
            "type": "Point", "coordinates": [round(lla[1], 9), round(lla[0], 9), round(lla[2], 3)]}
        features.append({"type": "Feature", "id": p.name, "geometry": geometry,
                         "properties": properties(p, survey)})
    fc: dict[str, Any] = {"type": "FeatureCollection", "features": features}
    # Foreign members (RFC 7946 section 6.1): what the map_xyz / enu_m properties are in.
    if survey.frame is not None:
        o = survey.frame.origin
        fc["map_crs"] = survey.frame.crs_name
        fc["enu_origin"] = {"lat": o[0], "lon": o[1], "alt": o[2]}
    return fc


def write(survey: Survey) -> Path:
    """Write ``cameras.geojson``."""
    import json

    def plain(o: Any) -> Any:
        if isinstance(o, np.generic):
            return o.item()
        raise TypeError(type(o).__name__)

    path = survey.output_dir / NAME
    atomic.write_text(path, json.dumps(build(survey), indent=1, default=plain) + "\n")
    return path
