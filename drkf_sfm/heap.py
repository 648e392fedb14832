"""Hand freed heap memory back to the operating system.

glibc's allocator keeps memory that a program frees and reuses it, but it returns it to the
system only from the top of the heap. A stage that reads one feature set after another
(matching: about 150 KB per SIFT image, 2 MB per 4,096-keypoint image) leaves small live
blocks between the freed ones, so the freed memory stays in the process: the matcher's peak
RSS grew with the survey (0.62 GB at 2,000 photos, 1.77 GB at 10,000) although it holds at
most ``CACHE_IMAGES`` feature sets. ``malloc_trim`` gives back every free page, wherever it
is; calling it every few dozen images keeps the stage's memory flat for a negligible cost
(docs/results.md, "Stages by size").
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from functools import lru_cache


@lru_cache(maxsize=1)
def _malloc_trim():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc.malloc_trim  # glibc only; musl and others do not have it
    except (OSError, AttributeError):
        return None


def trim() -> bool:
    """Return the heap's free pages to the system; False where the C library cannot."""
    fn = _malloc_trim()
    if fn is None:
        return False
    fn(ctypes.c_size_t(0))
    return True


class Trimmer:
    """Call ``trim`` once every ``every`` calls of ``tick``."""

    def __init__(self, every: int):
        self.every, self.count = every, 0

    def tick(self) -> None:
        self.count += 1
        if self.count % self.every == 0:
            trim()
