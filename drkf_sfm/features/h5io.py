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

Crash safety (hloc issue #40), the simplest scheme that a test can kill:

1. One process writes, keeping the file open for the whole run and calling ``flush()`` after
   every image or pair, so on disk the file is always a consistent HDF5 file up to the last
   finished item.
2. Each group gets the attribute ``done`` written last. ``open_output`` deletes groups without
   it (and then-empty parents): those are the item that was being written when the run died.
   HDF5 may write metadata to disk in any order between flushes, so a group that has the
   marker but lacks a dataset, or whose arrays disagree in length, is deleted too (seen once
   in the SIGKILL test under heavy load: a KeyError on reading back).
3. The file is written with HDF5's default (earliest) format, not ``libver="latest"``: the
   newer superblock records "open for writing" and a SIGKILLed writer leaves a file that HDF5
   refuses to open without the ``h5clear`` tool. Killing a writer that flushes per item was
   tested to leave a file that opens.
4. If the file still cannot be opened (disk full, foreign corruption), it is renamed to
   ``X.h5.corrupt-<time>`` with a warning and the run starts a new file: lost work, never a
   crash loop. A file held by another process is a ``UserError`` instead (never renamed).

Root attributes record ``drkf_kind`` (features / matches), ``drkf_format`` and ``drkf_conf``
(the conf as canonical JSON); extending a file with a different conf raises ``UserError``
naming both. Files without these attributes (hloc's) are readable, but not extended.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Union

import h5py
import numpy as np

from ..errors import UserError

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
DONE = "done"
H5Like = Union[str, Path, h5py.File]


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


# ---------------------------------------------------------------- opening for writing

def check_output_path(path: str | Path) -> Path:
    """Create the parent folder and make sure ``path`` can be written; ``UserError`` if not."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"output {path} is a folder, not a file")
    blocker = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
    if blocker is not None:
        raise UserError(f"cannot create the folder of output {path}: {blocker} is a file")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create the folder of output {path}: {e.strerror or e}") from None
    if not os.access(path.parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise UserError(f"output {path} is not writable")
    return path


def _is_drkf(f: h5py.File) -> bool:
    return "drkf_kind" in f.attrs


def _open_append(path: Path) -> h5py.File:
    """Open ``path`` for appending; move an unreadable file aside and start a new one."""
    if not path.exists():
        return h5py.File(path, "w")
    try:
        return h5py.File(path, "a")
    except OSError as e:
        msg = str(e)
        if "unable to lock" in msg or ("already open" in msg and "h5clear" not in msg):
            raise UserError(f"{path} is open in another process (or in this one); "
                            "wait for it to finish or pick another output") from None
        bad = path.with_name(f"{path.name}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}")
        path.rename(bad)
        logger.warning(f"warning: {path} cannot be opened ({msg}); moved it to {bad.name} "
                       "and starting a new file")
        return h5py.File(path, "w")


def open_output(path: str | Path, kind: str, conf_json: str, overwrite: bool = False) -> h5py.File:
    """Open features/matches file ``path`` for writing with conf ``conf_json``.

    Checks it is writable, deletes it first when ``overwrite``, refuses a file written with
    another conf or by another tool, and removes half-written groups (see module doc).
    """
    path = check_output_path(path)
    if overwrite and path.exists():
        path.unlink()
    f = _open_append(path)
    try:
        if not _is_drkf(f):
            if len(f.keys()):
                raise UserError(f"{path} was not written by drkf-sfm (no conf recorded); "
                                "use --overwrite or another output file")
            f.attrs["drkf_kind"] = kind
            f.attrs["drkf_format"] = FORMAT_VERSION
            f.attrs["drkf_conf"] = conf_json
        old_kind = str(f.attrs["drkf_kind"])
        old = str(f.attrs.get("drkf_conf", ""))
        if old_kind != kind:
            raise UserError(f"{path} is a {old_kind} file, not a {kind} file")
        if old != conf_json:
            raise UserError(f"{path} was written with {_label(old)}, not {_label(conf_json)}"
                            f"{_difference(old, conf_json)}; use --overwrite or another output file")
        removed = repair(f, kind)
        if removed:
            logger.warning(f"warning: {path}: removed {len(removed)} half-written group(s) "
                           f"({', '.join(removed[:3])}) left by an interrupted run")
        f.flush()
    except BaseException:
        f.close()
        raise
    return f


def _difference(old_json: str, new_json: str) -> str:
    """`` (model.version: a -> b)``: the settings that differ, when the labels look alike."""
    def flat(d, prefix=""):
        out = {}
        for k, v in (d.items() if isinstance(d, dict) else ()):
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out
    try:
        a, b = flat(json.loads(old_json)), flat(json.loads(new_json))
    except (ValueError, TypeError):
        return ""
    diff = [f"{k}: {a.get(k)} -> {b.get(k)}" for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k) and not k.startswith("output")]
    return f" ({'; '.join(diff[:3])})" if diff else ""


def _label(conf_json: str) -> str:
    """A conf's ``output`` name (which encodes its settings), else the JSON itself."""
    try:
        return f"conf {json.loads(conf_json)['output']}"
    except (ValueError, KeyError, TypeError):
        return f"conf {conf_json or '(none)'}"


def _leaf_groups(f: h5py.Group) -> list[h5py.Group]:
    """Groups that directly hold datasets (an image's features, or a pair's matches)."""
    out = []

    def visit(group: h5py.Group):
        subgroups = []
        has_data = False
        for item in group.values():
            if isinstance(item, h5py.Dataset):
                has_data = True
            elif isinstance(item, h5py.Group):
                subgroups.append(item)
        if has_data:
            out.append(group)
        for g in subgroups:
            visit(g)

    visit(f)
    return out


# What a finished item holds. HDF5 may write metadata to disk in any order between flushes, so
# after a SIGKILL a group can carry its done-marker while a dataset is missing or cut short.
_REQUIRED = {"features": ("keypoints", "descriptors", "image_size"), "matches": ("matches0",)}


def _complete(g: h5py.Group, kind: str | None) -> bool:
    if DONE not in g.attrs:
        return False
    try:
        if kind == "features":
            n = g["keypoints"].shape[0]
            return g["descriptors"].shape[-1] == n and g["image_size"].shape == (2,) and \
                all(g[k].shape[:1] == (n,) for k in g if isinstance(g[k], h5py.Dataset)
                    and k not in ("descriptors", "image_size", "keypoints"))
        return all(k in g for k in _REQUIRED.get(kind, ()))
    except (KeyError, OSError, ValueError):
        return False


def repair(f: h5py.File, kind: str | None = None) -> list[str]:
    """Delete unfinished groups (no done-marker or, for ``kind``, missing / inconsistent
    datasets) and empty groups; returns the removed names."""
    removed = [g.name.lstrip("/") for g in _leaf_groups(f) if g.name != "/" and not _complete(g, kind)]
    for name in removed:
        del f[name]

    def prune(group: h5py.Group) -> bool:  # True if the group is now empty
        for key in list(group.keys()):
            item = group[key]
            if isinstance(item, h5py.Group) and DONE not in item.attrs and prune(item):
                removed.append(item.name.lstrip("/"))
                del group[key]
        return len(group) == 0

    prune(f)
    return removed


def _handle(file_or_path: H5Like, mode: str = "r"):
    """(file, should_close) for a path or an already open file."""
    if isinstance(file_or_path, (h5py.File, h5py.Group)):
        return file_or_path, False
    path = Path(file_or_path)
    if mode == "r" and not path.exists():
        raise UserError(f"{path} does not exist")
    try:
        return h5py.File(path, mode), True
    except OSError as e:
        raise UserError(f"cannot open {path}: {e}") from None


def open_input(path: str | Path) -> h5py.File:
    """Open a features/matches file read-only; ``UserError`` if missing or unreadable."""
    return _handle(path)[0]


def _replace_group(f: h5py.File, key: str) -> h5py.Group:
    if key in f:
        del f[key]
    return f.create_group(key)


# ---------------------------------------------------------------- features

def write_features(file_or_path: H5Like, name: str, pred: dict, image_size, *,
                   uncertainty: float | None = None) -> None:
    """Write one image's features: ``pred`` from an extractor (``descriptors`` (N, D)).

    ``image_size`` is the original (width, height). ``keypoints`` must already be in original
    pixels. Any other 1-D per-keypoint array in ``pred`` (``scales``, ``oris``) is written too.
    The done-marker goes last, then the file is flushed.
    """
    f, close = _handle(file_or_path, "a")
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
    f, close = _handle(file_or_path)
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
    f, close = _handle(file_or_path)
    try:
        strict = _is_drkf(f)
        return sorted(g.name.lstrip("/") for g in _leaf_groups(f)
                      if g.name != "/" and (not strict or DONE in g.attrs))
    finally:
        if close:
            f.close()


def read_conf(file_or_path: H5Like) -> dict | None:
    """The conf recorded in a drkf-sfm file, or None (hloc file)."""
    f, close = _handle(file_or_path)
    try:
        conf = f.attrs.get("drkf_conf")
        return json.loads(conf) if conf is not None else None
    finally:
        if close:
            f.close()


# ---------------------------------------------------------------- matches

def write_matches(h5file: H5Like, a: str, b: str, matches0, scores0) -> None:
    """Write pair (a, b): ``matches0`` int32 (N0,) (-1 = none), ``matching_scores0`` float32."""
    f, close = _handle(h5file, "a")
    try:
        m = np.asarray(matches0).reshape(-1)
        s = np.asarray(scores0, np.float32).reshape(-1)
        if len(m) != len(s):
            raise ValueError(f"matches0 ({len(m)}) and scores0 ({len(s)}) differ in length")
        g = _replace_group(f, names_to_pair(a, b))
        g.create_dataset("matches0", data=m.astype(np.int32))
        g.create_dataset("matching_scores0", data=s)
        g.attrs[DONE] = True
        f.flush()
    finally:
        if close:
            f.close()


def find_pair(f: h5py.File, a: str, b: str) -> tuple[str, bool] | None:
    """(key, reversed) of pair (a, b) stored in any order or separator, else None."""
    strict = _is_drkf(f)
    for key, rev in ((names_to_pair(a, b), False), (names_to_pair(b, a), True),
                     (names_to_pair_old(a, b), False), (names_to_pair_old(b, a), True)):
        if key in f and isinstance(f[key], h5py.Group) and "matches0" in f[key]:
            if not strict or DONE in f[key].attrs:
                return key, rev
    return None


def has_pair(file_or_path: H5Like, a: str, b: str) -> bool:
    """Whether pair (a, b) is stored complete, in either order."""
    f, close = _handle(file_or_path)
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
    f, close = _handle(file_or_path)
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
