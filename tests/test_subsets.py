"""Small neighbouring subsets of every shared survey: ``reconstruct`` registers at least as many
photos as pycolmap's own SIFT pipeline on the same photos (``bench.sfm_compare.subsets``).

The photos are downscaled copies (640 px, EXIF kept) so the six reconstructions fit the suite;
``pipelines/bench_subsets.py`` runs the full-size table.
"""

from __future__ import annotations

import pytest

from drkf_sfm.bench.sfm_compare import subsets
from drkf_sfm.sfm import exif

from conftest import SHARED

SURVEYS = ("caliterra", "seneca", "lewis")
SIZES = (4, 8)
SIDE = 640


def test_copies_keep_exif_and_neighbours_are_close(tmp_path):
    src = SHARED / "datasets" / "lewis" / "images"
    if not src.is_dir():
        pytest.skip("lewis not present")
    names = subsets.neighbours(src, 4)
    assert len(names) == 4 and names == sorted(names)
    out = subsets.copy_photos(src, names[:1], tmp_path / "small", side=SIDE)
    assert exif.read_gps(out / names[0]) == exif.read_gps(src / names[0])
    import cv2
    assert max(cv2.imread(str(out / names[0])).shape[:2]) == SIDE
    # the focal prior follows the resize (EXIF keeps the original pixel size)
    big, small = exif.camera_prior(src / names[0]), exif.camera_prior(out / names[0])
    assert small.focal == pytest.approx(big.focal * SIDE / max(big.width, big.height),
                                           rel=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("survey", SURVEYS)
def test_subsets_register_at_least_pycolmap_sift(survey, tmp_path):
    src = SHARED / "datasets" / survey / "images"
    if not src.is_dir():
        pytest.skip(f"{survey} not present")
    rows = []
    for n in SIZES:
        r = subsets.run_subset(src, n, tmp_path / f"n{n}", side=SIDE, device="cpu",
                               max_keypoints=2048)
        rows.append({"survey": survey, **r})
    print(subsets.markdown(rows))
    for r in rows:
        assert r["ours"]["registered"] >= r["sift"]["registered"], subsets.markdown(rows)
