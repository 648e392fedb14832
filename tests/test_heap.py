"""heap.trim gives freed heap memory back to the system (the matcher's flat memory)."""

import os
import subprocess
import sys

import pytest

from drkf_sfm import heap

# A fresh interpreter, so that this process's allocator state cannot decide the outcome: after
# one large block is freed, glibc serves 200 KB blocks from the heap instead of mmap; small
# live blocks between them keep the freed memory in the process until malloc_trim.
FRAGMENT = r"""
import sys
import numpy as np
from drkf_sfm import heap

def rss_mb():
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("VmRSS")) / 1024

np.ones(8 << 20, np.uint8)  # freed at once: raises glibc's mmap threshold to 8 MB
big, small = [], []
for _ in range(1500):
    big.append(np.ones(200_000, np.uint8))
    small.append(np.ones(16, np.uint8).tobytes() * 8)  # a live block after each big one
before = rss_mb()
big.clear()
kept = rss_mb()
ok = heap.trim()
after = rss_mb()
print(before, kept, after, ok)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_trim_returns_fragmented_free_memory():
    # glibc's own tuning variables would change the outcome (Dask's nanny, run by an earlier
    # test in this process, sets MALLOC_TRIM_THRESHOLD_ for its workers)
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", FRAGMENT], capture_output=True, text=True,
                         check=True, env=env).stdout.split()
    before, kept, after = map(float, out[:3])
    if out[3] != "True":
        pytest.skip("this C library has no malloc_trim")
    assert kept - after > 150  # of the 300 MB freed, most stayed in the process until trim
    assert after < before - 250


def test_trimmer_trims_every_n_ticks(monkeypatch):
    calls = []
    monkeypatch.setattr(heap, "trim", lambda: calls.append(1) or True)
    t = heap.Trimmer(3)
    for _ in range(10):
        t.tick()
    assert len(calls) == 3
