"""heap.trim gives freed heap memory back to the system (the matcher's flat memory)."""

import os
import subprocess
import sys

import pytest

from drkf_sfm import heap

# A fresh interpreter, so that this process's allocator state cannot decide the outcome. The
# blocks come from glibc's malloc itself (Python's and numpy's own allocators would decide where
# they land): 1,500 blocks of 200 KB, each followed by a small block that stays live, with the
# mmap threshold fixed above 200 KB so they come from the heap. Freeing the big ones leaves
# 300 MB of free pages between live blocks, which free() cannot give back; malloc_trim can.
FRAGMENT = r"""
import ctypes, ctypes.util
from drkf_sfm import heap

if heap._malloc_trim() is None:  # not glibc
    print(0, 0, 0, False)
    raise SystemExit
libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
libc.mallopt(M_MMAP_THRESHOLD, 1 << 20)
libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)  # so that free() itself never trims the heap's top

def rss_mb():
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("VmRSS")) / 1024

big, small = [], []
for _ in range(1500):
    p = libc.malloc(200_000)
    ctypes.memset(p, 1, 200_000)  # touched, so the pages count in RSS
    big.append(p)
    small.append(libc.malloc(64))
before = rss_mb()
for p in big:
    libc.free(p)
kept = rss_mb()
ok = heap.trim()
after = rss_mb()
print(before, kept, after, ok)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_trim_returns_fragmented_free_memory():
    # glibc's own tuning variables would change the outcome (Dask's nanny, run by an earlier
    # test in this process, sets MALLOC_TRIM_THRESHOLD_ for its workers)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MALLOC_", "GLIBC_TUNABLES"))}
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
