"""pipelines/camera_model_ba.py: model conversion keeps the calibration it can carry."""

from __future__ import annotations


import numpy as np
import pycolmap

from conftest import load_pipeline

cmb = load_pipeline("camera_model_ba")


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
