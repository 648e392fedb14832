"""The focal prior: sensor width, focal-plane tags, 35-mm equivalent of cropped frames, fallback."""

import pytest

from drkf_sfm.sfm.focal import focal_prior


def test_dji_16_9_frame_from_its_sensor_width():
    """A Phantom 3 (FC300S) 16:9 photo: 3.61 mm over the 6.17 mm sensor width, not the 35-mm
    equivalent taken over the 16:9 frame's diagonal (848 px)."""
    p = focal_prior({"Model": "FC300S", "FocalLength": 3.61, "FocalLengthIn35mmFilm": 20}, 1600, 900)
    assert p.source == "sensor" and p.focal == pytest.approx(3.61 / 6.17 * 1600)
    assert p.focal == pytest.approx(936, abs=1)


def test_35mm_equivalent_of_a_crop_refers_to_the_4_3_sensor():
    wide = focal_prior({"FocalLengthIn35mmFilm": 20}, 1600, 900)
    full = focal_prior({"FocalLengthIn35mmFilm": 20}, 1600, 1200)
    assert wide.source == "35mm" and wide.focal == pytest.approx(full.focal)
    assert full.focal == pytest.approx(20 / 43.27 * 2000, rel=1e-3)
    # a 3:2 frame: the equivalent is over the 36 mm long side
    assert focal_prior({"FocalLengthIn35mmFilm": 24}, 1500, 1000).focal == pytest.approx(24 / 36 * 1500, rel=1e-3)


def test_focal_plane_tags_win_unless_stale():
    tags = {"Model": "Canon PowerShot SX260 HS", "FocalLength": 4.5}
    agree = focal_prior(tags, 1600, 1200, focal_plane_px=1161.7)
    assert agree.source == "focal_plane" and agree.focal == 1161.7
    stale = focal_prior(tags, 1600, 1200, focal_plane_px=2904.3)  # tags of the 4000 px original
    assert stale.source == "sensor" and stale.focal == pytest.approx(4.5 / 6.17 * 1600)
    unknown_camera = focal_prior({"FocalLength": 4.5}, 1600, 1200, focal_plane_px=2904.3)
    assert unknown_camera.source == "focal_plane"


def test_fallback_and_uncertainties():
    p = focal_prior({}, 1600, 1200)
    assert p.source == "fallback" and not p.known and p.focal == 1920
    stds = [focal_prior(t, 1600, 1200, fp).rel_std for t, fp in
            (({"Model": "FC330", "FocalLength": 3.6}, None), ({"FocalLength": 3.6}, 900.0),
             ({"FocalLengthIn35mmFilm": 20}, None), ({}, None))]
    assert stds == sorted(stds)
