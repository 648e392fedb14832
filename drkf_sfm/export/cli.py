"""Sub-command ``export``: the survey outputs (LAS/LAZ, GeoJSON, KML, report.html) of an
existing ``reconstruct`` output folder."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``export`` to the ``drkf-sfm`` parser."""
    p = subparsers.add_parser(
        "export", help="output folder -> LAS/LAZ, GeoJSON, KML, DSM, orthophoto and report.html",
        description="Write the georeferenced point cloud (LAS 1.4, LAZ when lazrs or laszip is "
                    "installed), the cameras as GeoJSON and KML, the surface model dsm.tif and "
                    "orthophoto.tif (GeoTIFF, COG), and the self-contained "
                    "report.html of an existing 'reconstruct' output folder. 'reconstruct' "
                    "writes them itself; use this for another CRS or an older folder.")
    p.add_argument("output", type=Path, help="output folder of 'drkf-sfm reconstruct'")
    p.add_argument("--crs", default=None,
                   help="map CRS of the point cloud, e.g. EPSG:32614 (default: the WGS84 / UTM "
                        "zone of the survey, or the CRS given to the last export)")
    p.add_argument("--no-ortho", action="store_true",
                   help="do not write dsm.tif and orthophoto.tif")
    p.add_argument("--ortho-gsd", type=float, default=None, metavar="METRES",
                   help="the orthophoto's pixel size (default: the photos' ground sample distance)")
    p.add_argument("--images", type=Path, default=None,
                   help="the photo folder, for EXIF GPS (default: the one the last export of "
                        "this folder used)")
    p.set_defaults(func=_export)


def _export(args: argparse.Namespace) -> int:
    from . import write_all

    written = write_all(args.output, image_dir=args.images, crs=args.crs, strict=True,
                        ortho=not args.no_ortho, ortho_gsd=args.ortho_gsd)
    print(f"{len(written)} file(s) written in {args.output}: "
          + ", ".join(p.name for p in written))
    return 0
