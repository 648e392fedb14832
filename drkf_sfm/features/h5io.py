"""The HDF5 layouts of features.h5 and matches.h5: the one module that reads and writes them.

Layouts (hloc compatible, so hloc's readers and ours read each other's files):

- features.h5: one group per image, keyed by the image path relative to the image folder
  (``db/1.jpg`` is the nested group ``/db/1.jpg``), holding ``keypoints`` float32 (N, 2) in
  original-image pixels with the top-left pixel centre at (0, 0) (COLMAP import adds 0.5),
  ``scores`` float32 (N), ``descriptors`` float32 (D, N) and ``image_size`` int64
  (width, height) of the original image. ``keypoints`` carries hloc's ``uncertainty`` attribute.
  Optional per-keypoint arrays (``scales``, ``oris``) are written when the extractor gives them.
- matches.h5: one group per pair at ``names_to_pair(a, b)`` = ``a'/b'`` (``'``: ``/`` -> ``-``)
  holding ``matches0`` int32 (N0,) (index into b's keypoints, -1 = none) and
  ``matching_scores0`` float32 (N0,). Unlike hloc we keep float32 keypoints and int32 matches:
  float16 keypoints lose 2-4 px on 20-45 MP frames and int16 overflows past 32767 keypoints.
  Readers accept hloc's float16/int16 files and its old ``_`` pair separator.

Writing is crash-safe and resumable (``h5file``: one writer, a done-marker per group, repair
on open); ``open_output`` and ``open_input`` are re-exported here.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from .h5file import DONE, H5Like, handle, is_drkf, leaf_groups
from .h5file import FORMAT_VERSION, check_output_path, open_input, open_output, repair  # noqa: F401


# ---------------------------------------------------------------- names

def names_to_pair(a: str, b: str, separator: str = "/") -> str:
    """hloc's pair key: ``a'`` + separator + ``b'`` with ``/`` replaced by ``-`` in each name."""
    return separator.join((a.replace("/", "-"), b.replace("/", "-")))


def names_to_pair_old(a: str, b: str) -> str:
    """hloc's key before PR #159 (``_`` separator)."""
    return names_to_pair(a, b, separator="_")


def key_collisions(names) -> dict[str, str]:
    """Names whose pair-key form (``/`` -> ``-``) equals that of an earlier name (sorted order).

    ``x/y.jpg`` and ``x-y.jpg`` would share matches.h5 groups, so the later one's pairs must be
    left out. Returns {later name: the name it collides with}.
    """
    first: dict[str, str] = {}
    out = {}
    for n in sorted(set(names)):
        kept = first.setdefault(n.replace("/", "-"), n)
        if kept != n:
            out[n] = kept
    return out


# ---------------------------------------------------------------- features

def _replace_group(f: h5py.File, key: str) -> h5py.Group:
    if key in f:
        del f[key]
    return f.create_group(key)


def write_features(file_or_path: H5Like, name: str, pred: dict, image_size, *,
                   uncertainty: float | None = None) -> None:
    """Write one image's features: ``pred`` from an extractor (``descriptors`` (N, D)).

    ``image_size`` is the original (width, height). ``keypoints`` must already be in original
    pixels. Any other 1-D per-keypoint array in ``pred`` (``scales``, ``oris``) is written too.
    The done-marker goes last, then the file is flushed.
    """
    f, close = handle(file_or_path, "a")
    try:
        kp = np.asarray(pred["keypoints"], np.float32).reshape(-1, 2)
        n = len(kp)
        desc = np.asarray(pred["descriptors"], np.float32)
        if desc.ndim != 2 or len(desc) != n:
            raise ValueError(f"descriptors must be (N={n}, D), got {desc.shape}")
        scores = np.asarray(pred.get("scores", np.zeros(n)), np.float32).reshape(n)
        g = _replace_group(f, name)
        d = g.create_dataset("keypoints", data=kp)
        if uncertainty is not None:
            d.attrs["uncertainty"] = float(uncertainty)
        g.create_dataset("scores", data=scores)
        g.create_dataset("descriptors", data=np.ascontiguousarray(desc.T))
        g.create_dataset("image_size", data=np.asarray(image_size, np.int64).reshape(2))
        for key, value in pred.items():
            if key not in ("keypoints", "scores", "descriptors", "image_size"):
                value = np.asarray(value)
                if value.shape[:1] == (n,):
                    g.create_dataset(key, data=value.astype(np.float32))
        g.attrs[DONE] = True
        f.flush()
    finally:
        if close:
            f.close()


def read_features(file_or_path: H5Like, name: str) -> dict[str, np.ndarray]:
    """One image's features: ``keypoints`` float32 (N, 2), ``scores`` float32 (N),
    ``descriptors`` float32 (D, N) as stored, ``image_size`` int64 (2,), plus any extras.

    Reads hloc files too: float16 arrays are cast to float32, ``keypoint_scores`` (DISK,
    ALIKED) becomes ``scores``, missing scores are zeros.
    """
    f, close = handle(file_or_path)
    try:
        if name not in f:
            raise KeyError(f"no features for image {name!r} in {f.filename}")
        g = f[name]
        out = {}
        for key, d in g.items():
            if isinstance(d, h5py.Dataset):
                v = d[()]
                out[key] = v.astype(np.float32) if np.issubdtype(v.dtype, np.floating) else v
        if "uncertainty" in g["keypoints"].attrs:
            out["uncertainty"] = float(g["keypoints"].attrs["uncertainty"])
        out["keypoints"] = out["keypoints"].reshape(-1, 2)
        n = len(out["keypoints"])
        if "scores" not in out:
            out["scores"] = out.pop("keypoint_scores", np.zeros(n, np.float32)).astype(np.float32)
        if "image_size" in out:
            out["image_size"] = np.asarray(out["image_size"], np.int64)
        return out
    finally:
        if close:
            f.close()


def list_names(file_or_path: H5Like) -> list[str]:
    """Image names with complete features (all groups for files not written by drkf-sfm)."""
    f, close = handle(file_or_path)
    try:
        strict = is_drkf(f)
        return sorted(g.name.lstrip("/") for g in leaf_groups(f)
                      if g.name != "/" and (not strict or DONE in g.attrs))
    finally:
        if close:
            f.close()


def read_conf(file_or_path: H5Like) -> dict | None:
    """The conf recorded in a drkf-sfm file, or None (hloc file)."""
    f, close = handle(file_or_path)
    try:
        conf = f.attrs.get("drkf_conf")
        return json.loads(conf) if conf is not None else None
    finally:
        if close:
            f.close()


# ---------------------------------------------------------------- matches

def write_matches(h5file: H5Like, a: str, b: str, matches0, scores0,
                  attrs: dict | None = None) -> None:
    """Write pair (a, b): ``matches0`` int32 (N0,) (-1 = none), ``matching_scores0`` float32,
    and ``attrs`` (numbers about the pair, e.g. ``steer_power``) on the pair's group."""
    f, close = handle(h5file, "a")
    try:
        m = np.asarray(matches0).reshape(-1)
        s = np.asarray(scores0, np.float32).reshape(-1)
        if len(m) != len(s):
            raise ValueError(f"matches0 ({len(m)}) and scores0 ({len(s)}) differ in length")
        g = _replace_group(f, names_to_pair(a, b))
        g.create_dataset("matches0", data=m.astype(np.int32))
        g.create_dataset("matching_scores0", data=s)
        for key, value in (attrs or {}).items():
            g.attrs[key] = value
        g.attrs[DONE] = True
        f.flush()
    finally:
        if close:
            f.close()


def pair_attribute_counts(path: str | Path, name: str) -> dict[str, int]:
    """How many pairs of a matches file carry each value of attribute ``name`` (e.g. the
    steered matcher's ``steer_power``), as {str(value): count}; empty when none has it."""
    counts: dict[str, int] = {}
    with h5py.File(path, "r") as f:
        def visit(_, item) -> None:
            if isinstance(item, h5py.Group) and name in item.attrs and "matches0" in item:
                key = str(item.attrs[name])
                counts[key] = counts.get(key, 0) + 1
        f.visititems(visit)
    return dict(sorted(counts.items()))


def find_pair(f: h5py.File, a: str, b: str) -> tuple[str, bool] | None:
    """(key, reversed) of pair (a, b) stored in any order or separator, else None."""
    strict = is_drkf(f)
    for key, rev in ((names_to_pair(a, b), False), (names_to_pair(b, a), True),
                     (names_to_pair_old(a, b), False), (names_to_pair_old(b, a), True)):
        if key in f and isinstance(f[key], h5py.Group) and "matches0" in f[key]:
            if not strict or DONE in f[key].attrs:
                return key, rev
    return None


def has_pair(file_or_path: H5Like, a: str, b: str) -> bool:
    """Whether pair (a, b) is stored complete, in either order."""
    f, close = handle(file_or_path)
    try:
        return find_pair(f, a, b) is not None
    finally:
        if close:
            f.close()


def read_matches(file_or_path: H5Like, a: str, b: str) -> tuple[np.ndarray, np.ndarray]:
    """Matches of (a, b) as (K, 2) int64 keypoint indices (column 0 in a) and scores (K,).

    Finds the pair stored as (a, b) or (b, a) (then swaps the columns), with the ``/`` or the
    old ``_`` separator; reads hloc's int16/float16 datasets. ``KeyError`` if absent.
    """
    f, close = handle(file_or_path)
    try:
        found = find_pair(f, a, b)
        if found is None:
            raise KeyError(f"no matches for pair ({a!r}, {b!r}) in {f.filename}")
        key, rev = found
        m0 = f[key]["matches0"][()].astype(np.int64)
        s0 = (f[key]["matching_scores0"][()].astype(np.float32) if "matching_scores0" in f[key]
              else np.ones(len(m0), np.float32))
        idx = np.flatnonzero(m0 >= 0)
        matches = np.stack([idx, m0[idx]], -1).astype(np.int64).reshape(-1, 2)
        scores = s0[idx]
        if rev:
            matches = np.ascontiguousarray(matches[:, ::-1])
        return matches, scores
    finally:
        if close:
            f.close()
