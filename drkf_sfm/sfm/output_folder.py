"""The output folder of a run: created and checked up front, and locked while a run uses it."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

from ..errors import UserError


@contextlib.contextmanager
def output_lock(output_dir: Path) -> Iterator[None]:
    """Hold ``OUT/.lock`` for the run; a second concurrent run stops with a clear message.

    An OS-level lock (flock) is released by the kernel when the process dies, so a crashed
    run never leaves a stale lock behind.
    """
    path = output_dir / ".lock"
    try:
        f = open(path, "a+")
    except OSError as e:
        raise UserError(f"cannot write to the output folder {output_dir}: {e.strerror}") from e
    try:
        try:
            import fcntl
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # no flock (Windows): best effort, no lock
            pass
        except OSError:
            f.seek(0)
            pid = f.read().strip() or "?"
            raise UserError(f"another drkf-sfm run (pid {pid}) is using {output_dir}; wait for "
                            "it to finish or choose another --output") from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        yield
    finally:
        f.close()


def prepare_output(output_dir: str | Path) -> Path:
    output_dir = Path(output_dir)
    if output_dir.exists() and not output_dir.is_dir():
        raise UserError(f"the output {output_dir} exists and is not a folder")
    try:
        output_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create the output folder {output_dir}: {e.strerror}") from e
    if not os.access(output_dir, os.W_OK | os.X_OK):
        raise UserError(f"cannot write to the output folder {output_dir}")
    return output_dir
