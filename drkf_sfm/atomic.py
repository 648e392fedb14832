"""Atomic file writes: write a temp file beside the target, then rename it over the target.

A run that is killed mid-write leaves the previous file (or none), never a truncated one, so a
resumed run can trust every file it finds. The temp name carries the process id because runs may
share an output folder or cache and write the same file at once; the last rename wins whole.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator


@contextmanager
def atomic_path(path: str | Path, suffix: str = "") -> Iterator[Path]:
    """Yield a temp path to write; on success it replaces ``path``, on error it is removed.

    ``suffix`` is appended to the temp name for writers that insist on an extension
    (``np.savez`` adds ``.npz`` to any name that lacks it).
    """
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp{suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_json(path: str | Path, data: Any, indent: int | None = 1,
               default: Callable[[Any], Any] | None = None) -> Path:
    """Write ``data`` as JSON to ``path`` atomically."""
    return write_text(path, json.dumps(data, indent=indent, default=default) + "\n")
