"""``drkf-sfm simulate-survey``: a thin argparse front end to ``sim.simulate``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import UserError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, e.g. 640x480, not {text!r}")
    return w, h


def register(subparsers) -> None:
    """Add the ``simulate-survey`` sub-command."""
    from .simulate import SimConf

    d = SimConf()
    p = subparsers.add_parser(
        "simulate-survey", help="render a simulated drone survey with exact ground truth",
        description="Render N photos of a textured, gently rolling ground from a lawn-mower "
                    "flight plan into OUT/images (JPEG with EXIF GPS, altitude, focal, make "
                    "and model) and write OUT/truth.json (K, R, t, centres in ENU and WGS84). "
                    "Re-running the same command completes an interrupted survey.")
    p.add_argument("output", type=Path, help="output folder")
    p.add_argument("--photos", type=int, required=True, help="number of photos")
    p.add_argument("--size", type=_size, default=(d.width, d.height), metavar="WxH",
                   help="photo size in pixels (default 640x480)")
    p.add_argument("--altitude", type=float, default=d.altitude,
                   help="flying height above the mean ground, m (default %(default)s)")
    p.add_argument("--overlap", type=float, default=d.overlap,
                   help="forward overlap, 0-1 (default %(default)s)")
    p.add_argument("--sidelap", type=float, default=d.sidelap,
                   help="side overlap between strips, 0-1 (default %(default)s)")
    p.add_argument("--heading", type=float, default=d.heading,
                   help="strip direction, degrees clockwise from north (default %(default)s)")
    p.add_argument("--yaw-jitter", type=float, default=d.yaw_jitter,
                   help="std of the heading of each photo, degrees (default %(default)s)")
    p.add_argument("--tilt-jitter", type=float, default=d.tilt_jitter,
                   help="std of pitch and roll, degrees (default %(default)s)")
    p.add_argument("--oblique", type=float, default=d.oblique,
                   help="forward tilt from nadir, degrees (default %(default)s: nadir)")
    p.add_argument("--camera", choices=("pinhole", "opencv"), default=d.camera,
                   help="pinhole, or OPENCV with mild lens distortion (default %(default)s)")
    p.add_argument("--hfov", type=float, default=d.hfov,
                   help="horizontal field of view, degrees (default %(default)s)")
    p.add_argument("--relief", type=float, default=None,
                   help="terrain relief, m (default 6%% of the altitude)")
    p.add_argument("--texture", default=None, metavar="IMAGE|FOLDER|procedural|rows|snow|park",
                   help="photos to texture the ground with, 'procedural', 'rows' (repetitive crop "
                        "rows), 'snow' (near featureless) or 'park' (weak grass, painted parking "
                        "lines, autumn trees) (default: the shared seneca and lewis "
                        "surveys, else procedural)")
    p.add_argument("--rolling-shutter", type=float, default=d.rolling_shutter, metavar="SECONDS",
                   help="sensor readout time, top row first (default 0: global shutter)")
    p.add_argument("--speed", type=float, default=d.speed,
                   help="flying speed along the strips, m/s (default %(default)s)")
    p.add_argument("--k1", type=float, default=None,
                   help="with --camera opencv: radial distortion k1 (a wide lens: -0.25)")
    p.add_argument("--gps-altitude-drift", type=float, default=d.gps_altitude_drift, metavar="M",
                   help="EXIF altitude error growing linearly to M over the flight (default 0)")
    p.add_argument("--wrong-gps", type=int, default=d.wrong_gps, metavar="N",
                   help="N photos whose EXIF GPS is 80-150 m off (default 0)")
    p.add_argument("--groups", type=int, default=d.groups, metavar="SKIP",
                   help="photos in groups of 2-4 consecutive shots of a longer flight, SKIP "
                        "shots left out between groups (default 0: every shot)")
    p.add_argument("--gps-noise", type=float, nargs=2, default=list(d.gps_noise),
                   metavar=("H", "V"), help="EXIF GPS error std, m (default %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="random seed (default 0)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .simulate import SimConf, simulate

    w, h = args.size
    conf = SimConf(photos=args.photos, width=w, height=h, altitude=args.altitude,
                   overlap=args.overlap, sidelap=args.sidelap, heading=args.heading,
                   yaw_jitter=args.yaw_jitter, tilt_jitter=args.tilt_jitter,
                   oblique=args.oblique, camera=args.camera, hfov=args.hfov,
                   relief=args.relief, texture=args.texture, gps_noise=tuple(args.gps_noise),
                   seed=args.seed, rolling_shutter=args.rolling_shutter, speed=args.speed,
                   k1=args.k1, gps_altitude_drift=args.gps_altitude_drift,
                   wrong_gps=args.wrong_gps, groups=args.groups)
    if args.output.exists() and not args.output.is_dir():
        raise UserError(f"the output {args.output} exists and is not a folder")
    truth = simulate(conf, args.output)
    print(f"{len(truth.names)} photos -> {args.output / 'images'}; ground truth "
          f"{args.output / 'truth.json'}")
    return 0
