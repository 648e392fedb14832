"""Which image pairs to match: exhaustive, sequential, or GPS nearest neighbours.

Pairs files are hloc's plain text: one pair per line, two image names (relative to the image
folder) separated by whitespace. A name that hloc's format cannot hold (whitespace, quotes,
backslashes) is written shell-quoted (``'IMG 0001.jpg'``) and read back with ``shlex``; every
other name is written as is, so ordinary files stay hloc-readable. Pairs are returned as (a, b) with a before b in the name
order given, without duplicates or self-pairs.
"""

from __future__ import annotations

import logging
import re
import shlex
from pathlib import Path

import numpy as np

from ..atomic import write_text
from ..errors import UserError
from ..features.h5io import check_output_path
from ..features.images import list_images

logger = logging.getLogger(__name__)

STRATEGIES = ("gps", "exhaustive", "sequential")
EXHAUSTIVE_FALLBACK_MAX = 100  # above this, images without GPS fall back to sequential pairs

Pair = tuple[str, str]

# Names with these characters are quoted in pairs files; a line holding a quote is parsed
# with shlex (only safe because every name with a backslash or quote is itself quoted).
_NEEDS_QUOTES = re.compile(r"[\s'\"\\]")


def exhaustive(names: list[str]) -> list[Pair]:
    """All n(n-1)/2 pairs (i < j)."""
    return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))]


def sequential(names: list[str], overlap: int = 10) -> list[Pair]:
    """Each image with the next ``overlap`` images in the given order (video / flight lines)."""
    if overlap < 1:
        raise UserError(f"overlap must be at least 1, not {overlap}")
    return [(names[i], names[j]) for i in range(len(names))
            for j in range(i + 1, min(i + 1 + overlap, len(names)))]


def read_gps(image_dir: Path, names: list[str]) -> dict[str, tuple[float, float, float | None] | None]:
    """EXIF GPS of each image as (latitude deg, longitude deg, altitude m or None), or None
    (``sfm.exif.read_gps``, the reader every stage uses; ``sfm.survey`` reads it once per run)."""
    from ..sfm.exif import read_gps as read_one

    out = {}
    for name in names:
        path = Path(image_dir) / name
        if not path.is_file():
            logger.warning(f"warning: cannot read {name} for its GPS position")
        out[name] = read_one(path) if path.is_file() else None
    return out


def wgs84_to_ecef(lat_lon_alt: np.ndarray) -> np.ndarray:
    """(N, 3) latitude deg, longitude deg, height m -> (N, 3) earth-centred metres (WGS84)."""
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    lat, lon = np.radians(lat_lon_alt[:, 0]), np.radians(lat_lon_alt[:, 1])
    h = lat_lon_alt[:, 2]
    n = a / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    return np.stack([(n + h) * np.cos(lat) * np.cos(lon), (n + h) * np.cos(lat) * np.sin(lon),
                     (n * (1 - e2) + h) * np.sin(lat)], -1)


def _brute_neighbors(xyz: np.ndarray, k: int, radius_m: float | None) -> list[tuple[int, int]]:
    """The n x n reference of ``nearest_neighbors`` (tests compare the two; small n only)."""
    d2 = ((xyz[:, None, :] - xyz[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    if radius_m is not None:
        d2[d2 > radius_m ** 2] = np.inf
    pairs = set()
    for i, row in enumerate(np.argsort(d2, axis=1, kind="stable")[:, :k]):
        pairs.update((min(i, int(j)), max(i, int(j))) for j in row if np.isfinite(d2[i, j]))
    return sorted(pairs)


def nearest_neighbors(xyz: np.ndarray, num_neighbors: int | None, radius_m: float | None,
                      chunk: int = 256) -> list[tuple[int, int]]:
    """Index pairs (i < j) where j is among the k nearest of i (or i of j), within the radius.

    Exact, in O(n k) memory and about O(n log n + n k) time (no n x n matrix): queries are
    taken in spatially compact chunks (sorted along the widest axis, then in slabs along the
    next), each against only the points inside its bounding box grown by a margin; a query
    whose k-th neighbour is farther than the margin (it might have missed a closer point) is
    redone with twice the margin. Ties are broken by the lower index.
    """
    xyz = np.asarray(xyz, np.float64)
    n = len(xyz)
    k = n - 1 if not num_neighbors else min(num_neighbors, n - 1)
    if n < 2 or k <= 0:
        return []
    extent = xyz.max(0) - xyz.min(0)
    axes = np.argsort(-extent)
    a0, a1 = axes[0], axes[1]
    # margin guess from the density on the two widest axes: k neighbours in a disc
    area = max(extent[a0] * extent[a1], extent[a0] * 1e-3, 1e-12)
    guess = 1.5 * np.sqrt(k * area / (np.pi * n)) + 1e-9
    by_x = np.argsort(xyz[:, a0], kind="stable")
    xs = xyz[by_x, a0]
    # chunks: slabs along the widest axis, each sorted along the second one
    slab = max(chunk, int(np.sqrt(n * chunk)))
    order = np.concatenate([s[np.argsort(xyz[s, a1], kind="stable")]
                            for s in np.array_split(by_x, max(1, -(-n // slab)))])
    found_i, found_j = [], []
    for start in range(0, n, chunk):
        queries = order[start:start + chunk]
        margin = radius_m if (radius_m is not None and not num_neighbors) else guess
        while len(queries):
            q = xyz[queries]
            lo, hi = q.min(0) - margin, q.max(0) + margin
            span = by_x[np.searchsorted(xs, lo[a0], "left"):np.searchsorted(xs, hi[a0], "right")]
            cand = np.sort(span[np.all((xyz[span] >= lo) & (xyz[span] <= hi), axis=1)])
            d2 = ((q[:, None, :] - xyz[None, cand, :]) ** 2).sum(-1)
            d2[cand[None, :] == queries[:, None]] = np.inf
            kk = min(k, len(cand) - 1)
            nn = np.argsort(d2, axis=1, kind="stable")[:, :kk]  # cand sorted: ties by index
            dn = np.take_along_axis(d2, nn, 1)
            complete = len(cand) == n
            # exact when the k-th neighbour lies within the margin (or all points were seen)
            if complete:
                ok = np.ones(len(queries), bool)
            elif kk == k:
                ok = dn[:, -1] <= margin ** 2
            else:  # fewer candidates than k: grow the margin
                ok = np.zeros(len(queries), bool)
            if radius_m is not None:
                dn = np.where(dn <= radius_m ** 2, dn, np.inf)
                if not complete and margin >= radius_m:
                    ok[:] = True  # every point within the radius was a candidate
            rows, cols = np.nonzero(np.isfinite(dn) & ok[:, None])
            found_i.append(queries[rows])
            found_j.append(cand[nn[rows, cols]])
            queries = queries[~ok]
            margin *= 2
    i, j = np.concatenate(found_i), np.concatenate(found_j)
    codes = np.unique(np.minimum(i, j) * n + np.maximum(i, j))
    return [(int(c // n), int(c % n)) for c in codes]


def from_gps(image_dir: Path, names: list[str], num_neighbors: int | None = 20,
             radius_m: float | None = None, *, overlap: int = 10,
             gps: dict | None = None, use_altitude: bool = False) -> list[Pair]:
    """Pairs of GPS nearest neighbours: each image with its ``num_neighbors`` nearest camera
    positions, only those within ``radius_m`` if given.

    Distances are horizontal (positions put on the ellipsoid, WGS84 -> ECEF) by default: the
    barometric EXIF altitude of consumer drones drifts by tens of metres over one flight (about
    100 m on caliterra), and for a survey camera the ground footprints overlap by horizontal
    offset. ``use_altitude`` measures in 3-D instead (orbits or multi-height flights with good
    heights); altitude then counts only when every image has one. Images without GPS are paired with all
    others (<= 100 images) or with their ``overlap`` sequential neighbours; with fewer than two
    GPS positions the whole set falls back the same way. ``gps``: precomputed ``read_gps``.
    """
    if not num_neighbors and radius_m is None:
        raise UserError("gps pairs need a number of neighbours or a radius")
    if radius_m is not None and radius_m <= 0:
        raise UserError(f"radius must be positive, not {radius_m}")
    gps = read_gps(image_dir, names) if gps is None else gps
    located = [i for i, n in enumerate(names) if gps.get(n) is not None]
    missing = [i for i in range(len(names)) if gps.get(names[i]) is None]
    fallback = "exhaustive" if len(names) <= EXHAUSTIVE_FALLBACK_MAX else f"sequential (overlap {overlap})"
    if len(located) < 2:
        logger.warning(f"warning: {len(names) - len(located)} of {len(names)} images have no GPS; "
                       f"using {fallback} pairs")
        return exhaustive(names) if len(names) <= EXHAUSTIVE_FALLBACK_MAX else sequential(names, overlap)
    pos = np.array([gps[names[i]] if gps[names[i]][2] is not None else (*gps[names[i]][:2], np.nan)
                    for i in located], np.float64)
    if not use_altitude or np.isnan(pos[:, 2]).any():
        pos[:, 2] = 0.0  # mixing heights with missing ones would distort distances
    idx = {(located[i], located[j]) for i, j in nearest_neighbors(wgs84_to_ecef(pos), num_neighbors, radius_m)}
    if missing:
        logger.warning(f"warning: {len(missing)} of {len(names)} images have no GPS "
                       f"(e.g. {names[missing[0]]}); pairing them {fallback}")
        for i in missing:
            partners = (range(len(names)) if len(names) <= EXHAUSTIVE_FALLBACK_MAX
                        else range(max(0, i - overlap), min(len(names), i + overlap + 1)))
            idx.update((min(i, j), max(i, j)) for j in partners if j != i)
    return [(names[i], names[j]) for i, j in sorted(idx)]


def _quote(name: str) -> str:
    return shlex.quote(name) if _NEEDS_QUOTES.search(name) else name


def write_pairs(pairs: list[Pair], path: Path, quote_special: bool = False) -> Path:
    """Write a pairs file (one ``a b`` per line), atomically.

    Strict hloc format by default: a name with whitespace is a ``UserError``. With
    ``quote_special`` (what the ``pairs`` stage uses) such names are shell-quoted instead;
    ``read_pairs`` reads both.
    """
    path = check_output_path(path)
    for a, b in pairs:
        for name in (a, b):
            if not name or "\n" in name or "\r" in name:
                raise UserError(f"image name {name!r} cannot be written to a pairs file")
            if not quote_special and _NEEDS_QUOTES.search(name):
                raise UserError(f"image name {name!r} contains whitespace or quotes; hloc pairs "
                                "files cannot hold it")
    return write_text(path, "".join(f"{_quote(a)} {_quote(b)}\n" for a, b in pairs))


def _split(line: str) -> list[str]:
    if "'" in line or '"' in line:
        try:
            return shlex.split(line, comments=False, posix=True)
        except ValueError:  # an unbalanced quote in a foreign file: plain split
            pass
    return line.split()


def read_pairs(path: Path) -> list[Pair]:
    """Read a pairs file; blank lines and ``#`` comments are skipped, extra columns ignored."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"pairs file {path} does not exist")
    pairs = []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            parts = _split(line)
            if not parts or line.lstrip().startswith("#"):
                continue
            if len(parts) < 2:
                raise UserError(f"{path}:{lineno}: expected two image names, got {line.strip()!r}")
            pairs.append((parts[0], parts[1]))
    return pairs


def main(image_dir: Path, output: Path, strategy: str = "gps", num_neighbors: int | None = 20,
         radius_m: float | None = None, overlap: int = 10,
         image_list: list[str] | None = None, gps: dict | None = None,
         use_altitude: bool = False) -> Path:
    """Write the pairs of the images in ``image_dir`` (or ``image_list``, names relative to
    it, in that order) chosen by ``strategy`` to ``output``. ``gps``: precomputed positions
    (name -> (lat, lon, alt) or None) for the ``gps`` strategy, else read from EXIF."""
    if strategy not in STRATEGIES:
        raise UserError(f"unknown pair strategy {strategy!r}; choose from {', '.join(STRATEGIES)}")
    names = list_images(image_dir) if image_list is None else list(dict.fromkeys(image_list))
    if not names:
        raise UserError(f"no images (jpg, jpeg, png, tif, tiff) in {image_dir}")
    check_output_path(output)
    if strategy == "exhaustive":
        pairs = exhaustive(names)
    elif strategy == "sequential":
        pairs = sequential(names, overlap)
    else:
        pairs = from_gps(image_dir, names, num_neighbors, radius_m, overlap=overlap, gps=gps,
                         use_altitude=use_altitude)
    write_pairs(pairs, output, quote_special=True)
    logger.info(f"{len(pairs)} {strategy} pairs of {len(names)} images -> {output}")
    return Path(output)
