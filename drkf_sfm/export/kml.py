"""The cameras as KML for Google Earth: one placemark per photo, and the GPS residuals as lines.

Placemarks sit where ``cameras.geojson`` puts them (camera centre, else EXIF GPS) and are
clamped to the ground: KML altitudes are above the geoid, ours are heights over the WGS84
ellipsoid, and a pin tens of metres underground helps nobody. Heights are in the description.
Green: registered; red: not registered.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from .. import atomic
from .geojson import position, properties
from .survey import Photo, Survey

NAME = "cameras.kml"
KML_NS = "http://www.opengis.net/kml/2.2"
# KML colours are aabbggrr.
STYLES = {"registered": "ff3cb44b", "unregistered": "ff3c14dc"}
ICON = "https://maps.google.com/mapfiles/kml/shapes/placemark_circle.png"


def _style_of(p: Photo) -> str:
    return "registered" if p.registered else "unregistered"


def _sub(parent: ET.Element, tag: str, text: str | None = None, **attrib: str) -> ET.Element:
    e = ET.SubElement(parent, tag, attrib)
    if text is not None:
        e.text = text
    return e


def _description(props: dict) -> str:
    rows = [f"{k}: {v}" for k, v in props.items() if v is not None and k != "name"]
    return "\n".join(rows)


def build(survey: Survey) -> ET.ElementTree:
    """The KML document."""
    kml = ET.Element("kml", xmlns=KML_NS)
    doc = _sub(kml, "Document")
    _sub(doc, "name", f"drkf-sfm cameras: {survey.output_dir.name}")
    for name, colour in STYLES.items():
        style = _sub(doc, "Style", id=name)
        icon = _sub(style, "IconStyle")
        _sub(icon, "color", colour)
        _sub(_sub(icon, "Icon"), "href", ICON)
        _sub(_sub(style, "LineStyle"), "color", colour)
    photos = _sub(doc, "Folder")
    _sub(photos, "name", "photos")
    for p in survey.photos:
        props = properties(p, survey)
        mark = _sub(photos, "Placemark", id=p.name)
        _sub(mark, "name", p.name)
        _sub(mark, "description", _description(props))
        _sub(mark, "styleUrl", f"#{_style_of(p)}")
        data = _sub(mark, "ExtendedData")
        for k, v in props.items():
            if v is not None and not isinstance(v, list):
                _sub(_sub(data, "Data", name=k), "value", str(v))
        _, lla = position(p)
        if lla is not None:
            point = _sub(mark, "Point")
            _sub(point, "altitudeMode", "clampToGround")
            _sub(point, "coordinates", f"{lla[1]:.9f},{lla[0]:.9f},{lla[2]:.3f}")
    lines = _sub(doc, "Folder")
    _sub(lines, "name", "GPS residuals (camera to EXIF GPS)")
    for p in survey.photos:
        if p.centre_lla is None or p.gps is None:
            continue
        mark = _sub(lines, "Placemark")
        _sub(mark, "name", f"{p.name}: {p.residual_h or 0.0:.1f} m")
        _sub(mark, "styleUrl", f"#{_style_of(p)}")
        line = _sub(mark, "LineString")
        _sub(line, "altitudeMode", "clampToGround")
        c, g = p.centre_lla, p.gps
        _sub(line, "coordinates", f"{c[1]:.9f},{c[0]:.9f},0 {g[1]:.9f},{g[0]:.9f},0")
    ET.indent(kml)
    return ET.ElementTree(kml)


def write(survey: Survey) -> Path:
    """Write ``cameras.kml``."""
    path = survey.output_dir / NAME
    with atomic.atomic_path(path) as tmp:
        build(survey).write(tmp, encoding="UTF-8", xml_declaration=True)
    return path
