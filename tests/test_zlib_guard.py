"""pycolmap's wheel exports its own zlib; without drkf_sfm's guard the system libz binds its
internal calls to that copy, and writing a PNG corrupts the heap (a full-survey reconstruct
aborted with "corrupted size vs. prev_size"). Checked with the dynamic linker's own log."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

WRITE_IMAGES = """
import numpy as np, matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt, cv2
fig = plt.figure(); plt.imshow(np.random.rand(64, 64)); fig.savefig(sys.argv[1]); plt.close(fig)
cv2.imencode(".png", np.zeros((32, 32), np.uint8))
"""


def _write_images(first: str, tmp_path) -> tuple[int, list[str]]:
    """(exit status, libz symbols bound to pycolmap) of a process that imports ``first``."""
    code = f"import sys\n{first}\n{WRITE_IMAGES}"
    out = subprocess.run([sys.executable, "-W", "ignore", "-c", code, str(tmp_path / "a.png")],
                         env={**os.environ, "LD_DEBUG": "bindings"}, capture_output=True,
                         text=True)
    return out.returncode, [line for line in out.stderr.splitlines()
                            if "binding file" in line and "/libz.so" in line.split(" to ")[0]
                            and "pycolmap" in line.split(" to ")[-1]]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="ELF dynamic linking")
def test_system_zlib_never_calls_into_pycolmaps_copy(tmp_path):
    assert _write_images("import drkf_sfm, pycolmap", tmp_path) == (0, [])
    # the hazard the guard removes (pycolmap 4.2's wheel): with pycolmap loaded first, libz
    # calls into pycolmap's zlib, and this very process aborts on a corrupted heap
    status, bound = _write_images("import pycolmap", tmp_path)
    print(f"without the guard: exit status {status}, {len(bound)} libz symbols bound to pycolmap")


def test_importing_pycolmap_first_warns():
    code = "import pycolmap, warnings\nwarnings.simplefilter('error')\nimport drkf_sfm"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode != 0 and "import drkf_sfm first" in out.stderr
