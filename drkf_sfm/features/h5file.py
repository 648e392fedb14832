"""Opening features.h5 / matches.h5: crash-safe appending, repair of unfinished groups.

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
4. A SIGKILL can also leave the superblock's end-of-file address older than objects written
   after it (seen once in the SIGKILL test under load: "addr overflow" while listing a group).
   HDF5 then cannot read those objects, nor delete links to them. ``open_output`` salvages
   such a file: every complete, readable item is copied into a new file that replaces it.
5. If the file still cannot be opened (disk full, foreign corruption), it is renamed to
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

from ..errors import UserError

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
DONE = "done"
H5Like = Union[str, Path, h5py.File]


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


def is_drkf(f: h5py.File) -> bool:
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
        return _start_over(path, f"cannot be opened ({msg})")


def _start_over(path: Path, why: str) -> h5py.File:
    """Move an unusable file aside as ``X.h5.corrupt-<time>`` and start a new one (module doc, 5)."""
    bad = path.with_name(f"{path.name}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}")
    path.rename(bad)
    logger.warning(f"warning: {path} {why}; moved it to {bad.name} and starting a new file")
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
        if not is_drkf(f):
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
        try:
            removed = repair(f, kind)
        except _UNREADABLE as e:
            f = _salvage(path, f, kind, e)
            removed = []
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


# what h5py raises for an object it cannot read (a link to an address past the end of the file)
_UNREADABLE = (RuntimeError, OSError, KeyError, ValueError)


class _Unreadable(RuntimeError):
    """Items of the file that HDF5 cannot read, so cannot delete either."""


def leaf_groups(f: h5py.Group, unreadable: list[str] | None = None) -> list[h5py.Group]:
    """Groups that directly hold datasets (an image's features, or a pair's matches). Objects
    HDF5 cannot read are skipped, and their names appended to ``unreadable`` if given."""
    out = []

    def children(group: h5py.Group):
        try:
            keys = list(group.keys())
        except _UNREADABLE:
            if unreadable is not None:
                unreadable.append(group.name)
            return
        for key in keys:
            try:
                yield group[key]
            except _UNREADABLE:
                if unreadable is not None:
                    unreadable.append(f"{group.name.rstrip('/')}/{key}")

    def visit(group: h5py.Group):
        subgroups = []
        has_data = False
        for item in children(group):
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
            arrays = [g[k] for k in g if isinstance(g[k], h5py.Dataset)]
            # the last element of each array: its data may lie past the end of the file (not
            # checked for pairs: too many to read at every open)
            return g["descriptors"].shape[-1] == n and g["image_size"].shape == (2,) and \
                all(d.shape[:1] == (n,) for d in arrays
                    if d.name.rsplit("/", 1)[-1] not in ("descriptors", "image_size", "keypoints")) and \
                all(_last_readable(d) for d in arrays)
        return all(k in g for k in _REQUIRED.get(kind, ()))
    except _UNREADABLE:
        return False


def _last_readable(d: h5py.Dataset) -> bool:
    if d.size:
        d[tuple(slice(s - 1, s) for s in d.shape)]
    return True


def repair(f: h5py.File, kind: str | None = None) -> list[str]:
    """Delete unfinished groups (no done-marker or, for ``kind``, missing / inconsistent
    datasets) and empty groups; returns the removed names."""
    unreadable: list[str] = []
    removed = [g.name.lstrip("/") for g in leaf_groups(f, unreadable)
               if g.name != "/" and not _complete(g, kind)]
    if unreadable:
        raise _Unreadable(f"{len(unreadable)} unreadable object(s): {', '.join(unreadable[:3])}")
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


def _salvage(path: Path, f: h5py.File, kind: str, why: Exception) -> h5py.File:
    """Copy every complete, readable item of open ``f`` into a new file that replaces ``path``
    (atomically: killed half-way, the old file stays); returns the new file, open to append."""
    tmp = path.with_name(f"{path.name}.salvage")
    kept = 0
    try:
        with h5py.File(tmp, "w") as out:
            for key, value in f.attrs.items():
                out.attrs[key] = value
            for g in leaf_groups(f):
                if g.name != "/" and _complete(g, kind):
                    try:
                        f.copy(g, out, name=g.name)
                        kept += 1
                    except _UNREADABLE:
                        pass
    except _UNREADABLE:  # not even the root reads
        f.close()
        tmp.unlink(missing_ok=True)
        return _start_over(path, f"cannot be read ({why})")
    f.close()
    os.replace(tmp, path)
    logger.warning(f"warning: {path} had unreadable parts left by an interrupted run ({why}); "
                   f"kept its {kept} complete item(s) in a rebuilt file")
    return h5py.File(path, "a")


def handle(file_or_path: H5Like, mode: str = "r"):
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
    return handle(path)[0]
