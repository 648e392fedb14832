"""The camera-model study (bench.sfm_compare.camera_models, pipelines/camera_model_ba.py):
model conversion keeps the calibration it can carry; the table rows."""

from __future__ import annotations

import numpy as np
import pycolmap

from drkf_sfm.bench import tables
from drkf_sfm.bench.sfm_compare import camera_models as cmb


def test_convert_carries_focal_principal_point_and_k1():
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=1600, height=1200,
                          params=[1215.0, 801.0, 599.0, -0.02], camera_id=3)
    new = cmb.convert(cam, "OPENCV")
    assert new.model.name == "OPENCV" and new.camera_id == 3
    np.testing.assert_allclose(new.params, [1215.0, 1215.0, 801.0, 599.0, -0.02, 0, 0, 0])
    pin = cmb.convert(cam, "PINHOLE")
    np.testing.assert_allclose(pin.params, [1215.0, 1215.0, 801.0, 599.0])
    back = cmb.convert(new, "SIMPLE_RADIAL")
    np.testing.assert_allclose(back.params, cam.params)


def test_table_rows():
    assert tables.camera_model_header().splitlines() == [
        "| camera model | mean reprojection error before / after BA (px) | parameters |",
        "|---|---|---|"]
    assert tables.camera_model_header(True).endswith("scale |\n|---|---|---|---|")
    assert tables.camera_model_row("RADIAL", 0.61234, 0.5, [1215.0, 801.25, -0.021]) == \
        "| RADIAL | 0.612 / 0.500 | 1215, 801.25, -0.021 |"
    row = tables.camera_model_row("OPENCV", 1, 1, [1], True,
                                  {"median_m": 0.125, "max_m": 2.0, "scale": 1.00004})
    assert row.endswith("| 1 | 0.12 / 2.00, 1.0000 |")
    assert tables.camera_model_row("OPENCV", 1, 1, [1], True, None).endswith("| 1 | - |")
