"""Check a reconstruct output folder's dsm.tif and orthophoto.tif against its own cameras.

    python pipelines/check_geotiffs.py OUT [OUT ...]

For each folder: both files open in rasterio; their CRS is the survey's UTM zone (from its cameras' GPS); every
registered camera's EXIF GPS position lies inside both files' bounds (the survey covers the
ground under its cameras); the orthophoto is a tiled COG with an alpha band and overviews;
the DSM has nodata set; and the stage's time against the map stage's. Prints one JSON line per
folder and exits non-zero if a check fails.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def check(out: Path) -> dict:
    import rasterio
    from pyproj import CRS, Transformer

    report = json.loads((out / "report.json").read_text())
    export = json.loads((out / "export.json").read_text())
    from drkf_sfm.export.crs import utm_epsg
    cams = json.loads((out / "cameras.geojson").read_text())["features"]
    gps = np.array([(f["properties"]["gps_lat"], f["properties"]["gps_lon"]) for f in cams
                    if f["properties"].get("registered") and f["properties"].get("gps_lat") is not None])
    row: dict = {"folder": str(out), "photos": report.get("images"), "registered": report.get("registered"),
                 "verdict": (report.get("verdict") or {}).get("verdict")}
    # the survey's UTM zone, from its cameras' GPS (unless the run asked for another CRS)
    crs_name = export.get("crs_requested") or f"EPSG:{utm_epsg(*np.median(gps, 0))}"
    checks = {}
    for name in ("dsm.tif", "orthophoto.tif"):
        with rasterio.open(out / name) as d:
            crs = CRS.from_user_input(d.crs.to_wkt())
            to_map = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
            x, y = to_map.transform(gps[:, 1], gps[:, 0])
            b = d.bounds
            inside = (x >= b.left) & (x <= b.right) & (y >= b.bottom) & (y <= b.top)
            info = {"crs": crs.to_string(), "size": [d.width, d.height], "res_m": round(d.res[0], 4),
                    "bounds": [round(v, 1) for v in b], "cameras_inside": f"{int(inside.sum())}/{len(inside)}"}
            checks[f"{name} opens"] = True
            checks[f"{name} holds every registered camera's GPS"] = bool(inside.all())
            checks[f"{name} CRS is {crs_name}"] = crs == CRS.from_user_input(crs_name)
            if name == "dsm.tif":
                checks["dsm.tif nodata set"] = d.nodata is not None
            else:
                checks["orthophoto.tif RGB + alpha, tiled, overviews"] = (
                    d.count == 4 and d.colorinterp[3].name == "alpha"
                    and d.profile.get("tiled", False) and len(d.overviews(1)) > 0)
            row[name] = info
    timings = report.get("timings_s") or {}
    ortho_s = (export.get("orthophoto") or {}).get("seconds")
    row.update(ortho_s=ortho_s, map_s=timings.get("map"),
               ortho_over_map=round(ortho_s / timings["map"], 3) if ortho_s and timings.get("map") else None,
               checks=checks, ok=all(checks.values()))
    return row


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__)
        return 2
    ok = True
    for folder in sys.argv[1:]:
        row = check(Path(folder))
        ok &= row["ok"]
        print(json.dumps(row))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
