"""The surface model and the orthophoto (export.dsm, export.orthophoto) of a real
reconstruction: GeoTIFF CRS, transform, nodata, alpha and overviews; a photo that sees nothing
changes nothing; gaps in the sparse points are filled, not stretched."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from conftest import ORTHO_GSD, copy_outputs
from drkf_sfm.export import dsm, orthophoto
from drkf_sfm.export import survey as survey_mod

rasterio = pytest.importorskip("rasterio")


@pytest.fixture
def run(caliterra_recon):
    return caliterra_recon


def test_the_geotiffs_carry_crs_transform_nodata_alpha_and_overviews(run):
    out = run["out"]
    survey = survey_mod.load(out, run["images"])
    cams = survey.frame.lla_to_map(np.array([p.centre_lla for p in survey.photos if p.centre_lla is not None]))
    with rasterio.open(out / "dsm.tif") as d:
        assert d.crs.to_epsg() == 32614 and d.count == 1 and d.dtypes[0] == "float32"
        assert d.nodata == dsm.NODATA
        z = d.read(1)
        valid = z != dsm.NODATA
        assert 0.3 < valid.mean() < 1.0  # the footprints, not the whole box
        heights = survey.frame.enu_to_map(np.array([p.xyz for p in survey.rec.points3D.values()]))[:, 2]
        assert np.percentile(heights, 1) - 1 < np.median(z[valid]) < np.percentile(heights, 99) + 1
        dsm_bounds = d.bounds
    with rasterio.open(out / "orthophoto.tif") as o:
        assert o.crs.to_epsg() == 32614 and o.count == 4 and set(o.dtypes) == {"uint8"}
        assert o.colorinterp[3] == rasterio.enums.ColorInterp.alpha
        assert o.res == pytest.approx((ORTHO_GSD, ORTHO_GSD))
        assert o.overviews(1) and o.profile["tiled"]
        b = o.bounds
        assert abs(b.left - dsm_bounds.left) < 1e-6 and abs(b.top - dsm_bounds.top) < 1e-6
        assert (cams[:, 0] > b.left).all() and (cams[:, 0] < b.right).all()
        assert (cams[:, 1] > b.bottom).all() and (cams[:, 1] < b.top).all()
        alpha = o.read(4)
        assert 0.3 < (alpha == 255).mean() < 1.0 and set(np.unique(alpha)) <= {0, 255}
        rgb = o.read((1, 2, 3))
        assert (rgb[:, alpha == 0] == 0).all() and rgb[:, alpha == 255].std() > 5
    info = json.loads((out / "export.json").read_text())["orthophoto"]
    assert info["photos_used"] >= 6 and info["gsd_m"] == pytest.approx(ORTHO_GSD)
    html = (out / "report.html").read_text()
    assert '<h2>Orthophoto</h2>' in html and 'alt="orthophoto"' in html


def test_a_photo_that_sees_nothing_changes_nothing(run):
    survey = survey_mod.load(run["out"], run["images"])
    names = sorted(im.name for im in survey.rec.images.values())
    c = survey.rec.find_image_with_name(names[0]).projection_center()
    ground = c + np.array([0.0, 0.0, -40.0])
    enu = ground + np.stack(np.meshgrid(np.linspace(-5, 5, 16), np.linspace(-5, 5, 16), [0.0]),
                            -1).reshape(-1, 3)
    far = enu + np.array([5000.0, 0.0, 0.0])
    _, score = orthophoto._project(survey, names[1], far)
    assert np.isneginf(score).all()
    photos = orthophoto._Photos(run["images"])
    with_all, total, won = orthophoto._render(survey, photos, names, enu, (16, 16), None)
    seeing = [n for n in names if np.isfinite(orthophoto._project(survey, n, enu)[1]).any()]
    blind = [n for n in names if n not in seeing]
    only, total2, won2 = orthophoto._render(survey, photos, seeing, enu, (16, 16), None)
    np.testing.assert_array_equal(with_all, only)
    assert set(won) == set(won2) and not set(won) & set(blind)


def test_gaps_in_the_points_are_filled_not_stretched(run, tmp_path):
    """The points of the eastern half removed: the surface still covers every footprint, the
    filled half stays within the heights of the kept points, nothing beyond the footprints."""
    out = copy_outputs(run["out"], tmp_path / "half")
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    xs = np.array([p.xyz[0] for p in rec.points3D.values()])
    cut = np.median(xs)
    for pid in [pid for pid, p in rec.points3D.items() if p.xyz[0] > cut]:
        rec.delete_point3D(pid)
    rec.write(str(out / "sparse" / "0"))
    survey = survey_mod.load(out, run["images"])
    full = survey_mod.load(run["out"], run["images"])
    half_s, full_s = dsm.build(survey, 0.05), dsm.build(full, 0.05)
    kept = survey.frame.enu_to_map(np.array([p.xyz for p in rec.points3D.values()]))[:, 2]
    z = half_s.z[half_s.valid]
    area = half_s.valid.sum() * half_s.cell ** 2  # the same footprints: the same area
    assert area == pytest.approx(full_s.valid.sum() * full_s.cell ** 2, rel=0.25)
    assert z.min() >= kept.min() - 0.5 and z.max() <= kept.max() + 0.5
    assert (half_s.z[~half_s.valid] == dsm.NODATA).all()


class _Image:
    def __init__(self, name: str, pose: pycolmap.Rigid3d):
        self.name, self.camera_id, self.has_pose, self._pose = name, 1, True, pose

    def cam_from_world(self) -> pycolmap.Rigid3d:
        return self._pose

    def projection_center(self) -> np.ndarray:
        return self._pose.inverse().translation


def _camera_looking_down(tilt_deg: float, height: float = 100.0) -> pycolmap.Rigid3d:
    """A camera at (0, 0, height) looking down, turned ``tilt_deg`` towards +y."""
    down = np.diag([1.0, -1.0, -1.0])  # camera x east, y south, z down: nadir
    t = np.radians(tilt_deg)
    tilt = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    R = tilt @ down  # cam_from_world
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ np.array([0.0, 0.0, height]))


def test_footprints_reach_no_farther_than_max_reach_heights():
    """A nadir photo's footprint is its corners on the ground; an oblique photo's far corners
    (they would reach kilometres towards the horizon) stop at MAX_REACH heights."""
    from types import SimpleNamespace

    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 500.0, 640, 480)
    images = {1: _Image("nadir.jpg", _camera_looking_down(0.0)),
              2: _Image("oblique.jpg", _camera_looking_down(55.0)),
              3: _Image("sky.jpg", _camera_looking_down(100.0))}
    rec = SimpleNamespace(images=images, cameras={1: cam})
    frame = SimpleNamespace(enu_to_map=lambda xyz: xyz)
    prints = dsm.footprints(SimpleNamespace(rec=rec, frame=frame), ground_z=0.0)
    assert set(prints) == {"nadir.jpg", "oblique.jpg"}  # the sky view is left out
    nadir = prints["nadir.jpg"]
    np.testing.assert_allclose(np.abs(nadir), [[64.0, 48.0]] * 4, atol=1e-6)  # 320/500 * 100 m
    reach = np.linalg.norm(prints["oblique.jpg"], axis=1)
    assert reach.max() == pytest.approx(dsm.MAX_REACH * 100.0)
    assert reach.min() < dsm.MAX_REACH * 100.0  # the near corners are the photo's own
