"""Could the GPS track choose the steerer power? Compare, pair by pair, three answers:

* the power the steered matcher chose (``steer_power`` in ``OUT/matches.h5``);
* the power of the pair's relative in-plane rotation in the finished model (``OUT/sparse/0``),
  the reference;
* the power from the GPS track: each photo's heading is the direction to the next photo in
  capture (name) order, the pair's in-plane turn the difference of the two headings.

    python pipelines/steer_power_vs_heading.py OUT IMAGES

Pairs that share ground (at least ``MIN_INLIERS`` verified inliers) only. Prints the agreement of
each with the model, overall and for pairs within 20 degrees of a power.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import h5py
import numpy as np
import pycolmap

from drkf_sfm.features import h5io
from drkf_sfm.sfm import exif, georef
from drkf_sfm.steerers import load

MIN_INLIERS = 100


def in_plane_deg(r0: np.ndarray, r1: np.ndarray) -> float:
    """Counter-clockwise (as displayed) turn of photo 1's content against photo 0's, both
    nadir-ish, from (R1 R0^T) about the optical axis; y points down in the image, so a
    counter-clockwise turn on screen is a negative angle in camera coordinates."""
    m = (r1 @ r0.T)[:2, :2]
    return float(-np.degrees(np.arctan2(m[1, 0] - m[0, 1], m[0, 0] + m[1, 1])) % 360)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("output", type=Path, help="a reconstruct output folder (steered matcher)")
    p.add_argument("images", type=Path)
    args = p.parse_args()
    rec = pycolmap.Reconstruction(str(args.output / "sparse" / "0"))
    conf = h5io.read_conf(args.output / "matches.h5") or {}
    order = load(Path(conf["steerer"]) if str(conf.get("steerer", "")).endswith(".npz")
                 else Path(__file__).resolve().parents[1] / "drkf_sfm" / "models" / "weights"
                 / "steerers" / f"{conf.get('steerer')}.npz").order
    step = 360 / order
    names = sorted(im.name for im in rec.images.values())
    gps = {n: exif.read_gps(args.images / n) for n in names}
    enu = georef.to_enu(gps, georef.enu_origin(gps))
    heading = {}
    for a, b in zip(names, names[1:] + names[-1:]):
        d = enu[b] - enu[a] if a != b else enu[a] - enu[names[-2]]
        heading[a] = np.degrees(np.arctan2(d[0], d[1]))  # clockwise from north
    # pairs that share ground: verified by geometry with at least MIN_INLIERS inliers (on a pair
    # that barely overlaps, every power gives about as many mutual matches: no power is right)
    with pycolmap.Database.open(str(args.output / "database.db")) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        inliers = {}
        for pair_id, n in zip(*db.read_two_view_geometry_num_inliers()):
            inliers[frozenset(int(i) for i in pycolmap.pair_id_to_image_pair(pair_id))] = int(n)
    rows = []
    with h5py.File(args.output / "matches.h5", "r") as f:
        def visit(key, g) -> None:
            if not isinstance(g, h5py.Group) or "steer_power" not in g.attrs:
                return
            a, b = key.split("/", 1)  # hloc's layout: one group per first photo
            ia, ib = rec.find_image_with_name(a), rec.find_image_with_name(b)
            if ia is None or ib is None or not (ia.has_pose and ib.has_pose):
                return
            if inliers.get(frozenset((ids[a], ids[b])), 0) < MIN_INLIERS:
                return
            ra, rb = (im.cam_from_world().rotation.matrix() for im in (ia, ib))
            turn = in_plane_deg(ra, rb)
            # a clockwise heading change turns the ground counter-clockwise in the photo
            gps_turn = (heading[b] - heading[a]) % 360
            rows.append((int(g.attrs["steer_power"]), turn, gps_turn))
        f.visititems(visit)
    if not rows:
        print("no steered pairs with both photos registered")
        return 1
    chosen, turn, gps_turn = (np.array(c) for c in zip(*rows))
    truth = np.round(turn / step).astype(int) % order
    from_gps = np.round(gps_turn / step).astype(int) % order
    off = np.abs(turn - step * np.round(turn / step))  # degrees from the nearest power
    clear = off <= 20
    print(f"{len(rows)} pairs, steerer order {order}")
    for label, guess in (("matcher", chosen), ("GPS track", from_gps)):
        steps = np.abs((guess - truth + order // 2) % order - order // 2)
        print(f"  {label}: {np.mean(steps == 0):.3f} of pairs at the model's power, "
              f"{np.mean(steps <= 1):.3f} within one step; {np.mean(steps[clear] == 0):.3f} of the "
              f"{clear.sum()} pairs within 20 deg of a power")
    return 0


if __name__ == "__main__":
    sys.exit(main())
