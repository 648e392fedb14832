"""Sub-commands ``reconstruct``, ``import`` and ``map``: thin calls into ``drkf_sfm.sfm``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import UserError
from ..features import confs as feature_confs
from ..matching import confs as match_confs
from .database import CAMERA_MODELS, CAMERA_MODES, DEFAULT_GPS_STD
from .mapping import MAPPERS

DEFAULT_FEATURES = feature_confs.DEFAULT


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--camera-mode", choices=CAMERA_MODES, default="per-camera",
                   help="one camera per make/model/size (default), one for all, or per image")
    p.add_argument("--camera-model", choices=("auto", *CAMERA_MODELS), default="auto",
                   help="COLMAP camera model; auto (default) maps with SIMPLE_RADIAL and frees the "
                        "OPENCV lens terms (k1 k2 p1 p2, fx fy) only where that is safe")
    p.add_argument("--gps-std", type=float, nargs=2, metavar=("H", "V"),
                   default=list(DEFAULT_GPS_STD),
                   help="GPS standard deviation in metres, horizontal and vertical "
                        "(default %(default)s)")
    p.add_argument("--no-priors", action="store_true",
                   help="do not use EXIF GPS as pose priors in bundle adjustment")
    p.add_argument("--verbose", action="store_true", help="show COLMAP's own log")


def _add_hold_focal(p: argparse.ArgumentParser) -> None:
    p.add_argument("--hold-focal", action="store_true",
                   help="with --camera-model auto: keep the focal at its EXIF prior while "
                        "mapping and free it in the lens refinement (maps small surveys up to "
                        "2x faster; large flat blocks can come out domed: docs/pipeline.md)")


def _add_vertical(p: argparse.ArgumentParser) -> None:
    p.add_argument("--georef-vertical", choices=("auto", "level", "gps"), default="auto",
                   help="geo-registration: 'level' takes the cameras' mean viewing direction "
                        "as down and uses GPS altitude only as an offset (drifting altitude "
                        "cannot tilt the model), 'gps' fits all three GPS axes, 'auto' "
                        "levels nadir surveys (default)")


EXIT_CODES = """exit status:
  0  verdict good or suspect (suspect: look at report.html before trusting the map)
  1  no model could be built
  2  a user error (bad input or options), printed as one line
  3  verdict failed: a model was built but its checks say it is wrong (with --keep-going: 0)
  130 interrupted (run the same command again to continue)
the verdict and its checks: report.json "verdict", docs/robustness.md"""


def _add_keep_going(p: argparse.ArgumentParser) -> None:
    p.add_argument("--keep-going", action="store_true",
                   help="exit 0 even when the verdict is 'failed' (the report still says so)")
    p.add_argument("--recover", choices=("auto", "always", "never"), default="auto",
                   help="when the verdict is not good, map again another way (focal held or "
                        "freed, stronger GPS priors, photos that contradict their GPS left out) "
                        "and keep the best attempt (default auto; always: try every rung)")
    p.add_argument("--no-ortho", action="store_true",
                   help="do not write the surface model dsm.tif and orthophoto.tif")
    p.add_argument("--ortho-gsd", type=float, default=None, metavar="METRES",
                   help="the orthophoto's pixel size (default: the photos' ground sample distance)")
    p.add_argument("--map-time-limit", type=float, default=None, metavar="SECONDS",
                   help="stop mapping (every pass included) after this long and keep the model "
                        "built so far (default: 20 s + 4 s a photo for 1600 x 1200 photos, less for "
                        "smaller ones; 0: no limit)")
    p.add_argument("--rolling-shutter-readout", type=float, default=0.0, metavar="MS",
                   help="the camera's rolling-shutter readout time in milliseconds (e.g. 33 for "
                        "a Phantom 4): after mapping, each observation is corrected for the "
                        "drone's motion during the readout, from the photos' EXIF capture "
                        "times (default 0: a global shutter, no correction)")


def _finish(command: str, output_dir: Path, fallback: str) -> int:
    """Print the verdict as the run's last lines; the exit status it implies."""
    import json

    try:
        rep = json.loads((output_dir / "report.json").read_text())
    except (OSError, ValueError):
        print(f"drkf-sfm {command}: {fallback}")
        return 0
    from .verdict import FAILED, summary_line

    v = rep.get("verdict")
    print(f"{rep.get('diagnosis') or fallback}")
    if v:
        print(summary_line(v, int(rep.get("images", 0))))
        for reason in v["reasons"][1:]:
            print(f"  also: {reason}")
        return 3 if v["verdict"] == FAILED else 0
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the SfM sub-commands to the ``drkf-sfm`` parser."""
    p = subparsers.add_parser(
        "reconstruct", help="photos -> geo-registered COLMAP model (all stages)",
        description="Extract features, pair, match, import into COLMAP, map, geo-register "
                    "to EXIF GPS and write a report. Re-run the same command to continue.",
        epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", type=Path, help="folder of photos")
    p.add_argument("--output", "-o", type=Path, required=True, help="output folder")
    p.add_argument("--features", default=DEFAULT_FEATURES,
                   help="feature conf (default %(default)s; e.g. drkf-v3, 0.4x its time, aliked-n16rot, sift)")
    measured = ", ".join(f"{m} for {f}" for f, m in match_confs.FOR_FEATURES.items())
    p.add_argument("--matcher", default=match_confs.AUTO, metavar="CONF",
                   help=f"matcher conf (default {match_confs.AUTO}: {measured}, {match_confs.DEFAULT} "
                        "otherwise; NAME@ratio=0.9 sets a setting; see drkf-sfm match --help)")
    p.add_argument("--pairs", choices=("gps", "exhaustive", "sequential"), default="gps")
    p.add_argument("--num-neighbors", type=int, default=20)
    p.add_argument("--max-keypoints", type=int, default=4096)
    p.add_argument("--resize-max", type=int, default=1600)
    p.add_argument("--device", default="auto")
    p.add_argument("--mapper", choices=MAPPERS, default="incremental",
                   help="pycolmap mapper: incremental (default), global (GLOMAP), "
                        "hierarchical (clusters mapped incrementally, then merged) or "
                        "gps-seeded (cameras placed at their GPS, oriented by rotation "
                        "averaging, then adjusted with the GPS priors: for surveys that "
                        "fragment; also a recovery rung)")
    p.add_argument("--mapper-option", action="append", default=[], metavar="NAME=VALUE",
                   help="a field of the mapper's pycolmap options (IncrementalPipelineOptions, "
                        "GlobalPipelineOptions, HierarchicalPipelineOptions), e.g. "
                        "mapper.init_min_num_inliers=50 (repeatable)")
    p.add_argument("--overwrite", action="store_true", help="redo every stage")
    from ..executor import add_arguments

    add_arguments(p, workers=False)
    _add_common(p)
    _add_vertical(p)
    _add_hold_focal(p)
    _add_keep_going(p)
    p.set_defaults(func=_reconstruct)

    p = subparsers.add_parser(
        "import", help="features.h5 + matches.h5 -> verified COLMAP database",
        description="Import features and matches (ours or hloc's) into a new COLMAP "
                    "database, with EXIF focal priors and GPS pose priors, and verify them.")
    p.add_argument("images", type=Path, help="folder of photos")
    p.add_argument("--database", type=Path, required=True)
    p.add_argument("--features", type=Path, required=True, help="features .h5")
    p.add_argument("--matches", type=Path, required=True, help="matches .h5")
    p.add_argument("--pairs", type=Path, required=True, help="pairs .txt")
    _add_common(p)
    p.set_defaults(func=_import)

    p = subparsers.add_parser(
        "map", help="COLMAP database -> model, geo-registration and report",
        description="Mapping (incremental, global or hierarchical) of a database made by "
                    "'import', then geo-registration to EXIF GPS, report.json and the survey "
                    "outputs.",
        epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", type=Path, help="folder of photos")
    p.add_argument("--database", type=Path, required=True)
    p.add_argument("--output", "-o", type=Path, required=True, help="output folder")
    p.add_argument("--no-priors", action="store_true",
                   help="ignore the database's pose priors in bundle adjustment")
    p.add_argument("--mapper", choices=MAPPERS, default="incremental",
                   help="pycolmap mapper (default %(default)s)")
    p.add_argument("--mapper-option", action="append", default=[], metavar="NAME=VALUE",
                   help="a field of the mapper's pycolmap options, as for reconstruct")
    p.add_argument("--camera-model", choices=("auto", "keep"), default="auto",
                   help="auto (default): refine the mapped model under OPENCV where that is "
                        "safe, as reconstruct does; keep: the database's cameras as they are")
    p.add_argument("--verbose", action="store_true", help="show COLMAP's own log")
    _add_vertical(p)
    _add_hold_focal(p)
    _add_keep_going(p)
    p.set_defaults(func=_map)


def _reconstruct(args: argparse.Namespace) -> int:
    from . import reconstruct

    conf = reconstruct.ReconstructConf(
        features=args.features, matcher=args.matcher, pairs=args.pairs,
        num_neighbors=args.num_neighbors,
        max_keypoints=args.max_keypoints, resize_max=args.resize_max or None, device=args.device,
        use_priors=not args.no_priors, verbose=args.verbose, overwrite=args.overwrite,
        camera_mode=args.camera_mode, camera_model=args.camera_model,
        gps_std=tuple(args.gps_std), georef_vertical=args.georef_vertical,
        mapper=args.mapper, mapper_options=_parse_options(args.mapper_option),
        hold_focal=args.hold_focal, executor=args.executor, cluster=args.cluster,
        map_time_limit=args.map_time_limit, recover=args.recover, ortho=not args.no_ortho,
        ortho_gsd=args.ortho_gsd, rolling_shutter_readout=_readout_s(args))
    rec = reconstruct.main(conf, args.images, args.output)
    if rec is None:  # the diagnosis and the verdict (failed) still end the run
        _finish("reconstruct", args.output, "no model could be built; see report.json")
        return 1
    status = _finish("reconstruct", args.output, f"{rec.num_reg_images()} images registered, "
                     f"{rec.num_points3D()} points -> {args.output / 'sparse' / '0'}")
    return 0 if args.keep_going else status


def _readout_s(args: argparse.Namespace) -> float:
    """``--rolling-shutter-readout`` in seconds (checked: 0-200 ms)."""
    ms = args.rolling_shutter_readout
    if not 0 <= ms <= 200:
        raise UserError(f"--rolling-shutter-readout takes 0-200 ms, not {ms:g}")
    return ms / 1000.0


def _parse_options(items: list[str]) -> dict:
    """``NAME=VALUE`` strings -> {name: value}, values read as JSON when they parse (and
    Python's ``True`` / ``False`` spelled either way), else kept as strings."""
    import json

    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise UserError(f"--mapper-option takes NAME=VALUE, not {item!r}")
        if value.strip().lower() in ("true", "false"):
            out[name] = value.strip().lower() == "true"
            continue
        try:
            out[name] = json.loads(value)
        except ValueError:
            out[name] = value
    return out


def _import(args: argparse.Namespace) -> int:
    from . import database

    database.import_features(args.images, args.database, args.features, args.matches,
                             args.pairs, camera_mode=args.camera_mode,
                             # auto: the database holds the camera the mapper starts from
                             camera_model="SIMPLE_RADIAL" if args.camera_model == "auto" else args.camera_model,
                             gps_std=None if args.no_priors else tuple(args.gps_std),
                             verbose=args.verbose)
    return 0


def _map(args: argparse.Namespace) -> int:
    from ..features.images import image_names
    from . import exif, reconstruct
    from .camera_model import check_hold_focal
    from .output_folder import output_lock, prepare_output

    if not args.database.is_file():
        raise UserError(f"the database {args.database} does not exist")
    check_hold_focal(args.hold_focal, args.camera_model)
    names = image_names(args.images)
    out = prepare_output(args.output)
    gps = {n: exif.read_gps(args.images / n) for n in names}
    with output_lock(out):
        rec = reconstruct.map_and_register(args.database, args.images, out, gps,
                                           use_priors=not args.no_priors,
                                           verbose=args.verbose,
                                           vertical=args.georef_vertical,
                                           mapper=args.mapper,
                                           mapper_options=_parse_options(args.mapper_option),
                                           camera_model=None if args.camera_model == "keep"
                                           else args.camera_model,
                                           hold_focal=args.hold_focal,
                                           time_limit_s=args.map_time_limit,
                                           recover=args.recover, ortho=not args.no_ortho,
                                           ortho_gsd=args.ortho_gsd,
                                           rolling_shutter_readout=_readout_s(args))
    if rec is None:
        print("drkf-sfm map: no model could be built")
        return 1
    status = _finish("map", out, f"{rec.num_reg_images()} images registered, "
                     f"{rec.num_points3D()} points -> {out / 'sparse' / '0'}")
    return 0 if args.keep_going else status
