"""Survey exports (LAS, GeoJSON, KML, report.html) of the real 8-photo caliterra reconstruction
that test_reconstruct builds too (conftest's session fixture), plus the frame maths alone."""

from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET
from html.parser import HTMLParser
from pathlib import Path

import laspy
import numpy as np
import pycolmap
import pyproj
import pytest

from drkf_sfm import cli, export
from drkf_sfm.errors import UserError
from drkf_sfm.export import crs as crs_mod
from drkf_sfm.export import figures, geojson, html_report, kml, las, survey
from drkf_sfm.export.survey import focus_box, height_mask, in_box
from drkf_sfm.sfm import exif, georef

from conftest import CALITERRA, CALITERRA_SUBSET, copy_outputs, load_pipeline  # noqa: E402

needs_data = pytest.mark.skipif(not CALITERRA.is_dir(), reason="caliterra dataset not present")
ORIGIN = (30.171, -98.090, 350.0)   # caliterra, Texas: UTM 14N
MM = 1e-3


# ---------------------------------------------------------------- frames (no model needed)
def test_enu_to_wgs84_agrees_with_pycolmap_and_round_trips():
    frame = crs_mod.Frame.for_origin(ORIGIN)
    enu = np.array([[0.0, 0.0, 0.0], [120.0, -80.0, 35.0], [-2500.0, 1800.0, -40.0]])
    lla = frame.enu_to_lla(enu)
    np.testing.assert_allclose(lla, georef.enu_to_lla(enu, ORIGIN), rtol=0, atol=1e-9)
    np.testing.assert_allclose(frame.lla_to_enu(lla), enu, atol=MM)
    xyz = frame.enu_to_map(enu)
    np.testing.assert_allclose(frame.lla_to_enu(frame.map_to_lla(xyz)), enu, atol=MM)
    # against PROJ directly: WGS84 -> UTM 14N
    utm = pyproj.Transformer.from_crs(4326, 32614, always_xy=True)
    np.testing.assert_allclose(xyz[:, :2], np.column_stack(utm.transform(lla[:, 1], lla[:, 0])),
                               atol=MM)


@pytest.mark.parametrize("lat, lon, epsg", [(30.17, -98.09, 32614), (-33.9, 151.2, 32756),
                                            (60.0, 5.0, 32632), (78.2, 15.6, 32633),
                                            (0.0, 179.99, 32660), (-0.1, -180.0, 32701)])
def test_utm_zone(lat, lon, epsg):
    assert crs_mod.utm_epsg(lat, lon) == epsg


def test_crs_in_feet_keeps_heights_in_the_same_unit():
    frame = crs_mod.Frame.for_origin(ORIGIN, "EPSG:2277")   # Texas central, US survey feet
    assert "foot" in frame.horizontal_unit
    a, b = frame.enu_to_map(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 10.0]]))
    assert b[2] - a[2] == pytest.approx(10.0 / 0.3048006, abs=1e-3)


@pytest.mark.parametrize("text", ["EPSG:999999", "not a crs", "EPSG:5773"])
def test_bad_crs_is_a_user_error(text):
    with pytest.raises(UserError, match="--crs"):   # 5773: a vertical datum, not a map CRS
        crs_mod.parse_crs(text)


def test_why_names_the_stage_a_photo_dropped_out_at():
    p = survey.Photo("a.jpg")
    assert "no features" in survey._why(p, set(), False, None)
    assert "separate model" in survey._why(p, {"a.jpg"}, True, "sparse/models/1")
    assert "no verified matches" in survey._why(p, {"a.jpg"}, True, None)
    p.verified_pairs, p.verified_matches, p.best_pair_matches = 2, 14, 9
    assert "too few verified matches" in survey._why(p, {"a.jpg"}, True, None)
    p.best_pair_matches = 120
    assert "could not place it" in survey._why(p, {"a.jpg"}, True, None)


# ---------------------------------------------------------------- on the real model
@pytest.fixture(scope="module")
def out(caliterra_recon) -> Path:
    """The shared reconstruction's output folder; reconstruct already wrote the exports."""
    assert caliterra_recon["rec"] is not None
    return caliterra_recon["out"]


@pytest.fixture(scope="module")
def report(out) -> dict:
    return json.loads((out / "report.json").read_text())


def _cloud(out: Path) -> Path:
    files = [out / n for n in (las.LAZ_NAME, las.LAS_NAME) if (out / n).is_file()]
    assert len(files) == 1, files
    assert files[0].name == (las.LAZ_NAME if las.laz_available() else las.LAS_NAME)
    return files[0]


@needs_data
def test_reconstruct_writes_every_export_and_remembers_the_photos(out, caliterra_recon):
    for name in ("cameras.geojson", "cameras.kml", "report.html", "export.json"):
        assert (out / name).is_file(), name
    cloud = _cloud(out)
    assert laspy.read(cloud).header.are_points_compressed == (cloud.suffix == ".laz")
    state = json.loads((out / "export.json").read_text())
    assert Path(state["image_dir"]) == caliterra_recon["images"].resolve()
    assert state["crs"] == "EPSG:32614"


@needs_data
def test_las_round_trip_crs_fields_and_camera_centres(out, report, caliterra_recon):
    cloud = laspy.read(_cloud(out))
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert str(cloud.header.version) == "1.4"
    assert cloud.header.point_format.id == 7
    assert len(cloud.points) == rec.num_points3D() > 200
    file_crs = cloud.header.parse_crs()
    assert file_crs is not None and file_crs.to_epsg() == 32614
    for dim in ("reprojection_error", "track_length", "point3d_id"):
        assert dim in cloud.point_format.extra_dimension_names, dim
    assert np.all(np.asarray(cloud.track_length) >= 2)
    rgb = np.column_stack([cloud.red, cloud.green, cloud.blue])
    assert rgb.max() > 10000 and len(np.unique(rgb, axis=0)) > 50   # photo colours

    # Every point, read back through the file's own CRS, is the model's point (1 mm steps).
    o = report["georegistration"]["origin"]
    origin = (o["lat"], o["lon"], o["alt"])
    to_wgs = pyproj.Transformer.from_crs(file_crs, 4326, always_xy=True)
    lon, lat = to_wgs.transform(np.asarray(cloud.x), np.asarray(cloud.y))
    lla = np.column_stack([lat, lon, np.asarray(cloud.z)])
    enu = np.array([v for v in georef.to_enu(dict(enumerate(map(tuple, lla))), origin).values()])
    model = np.array([rec.points3D[int(i)].xyz for i in np.asarray(cloud.point3d_id)])
    np.testing.assert_allclose(enu, model, atol=2 * MM)
    err = np.array([rec.points3D[int(i)].error for i in np.asarray(cloud.point3d_id)])
    np.testing.assert_allclose(np.asarray(cloud.reprojection_error), err, rtol=1e-5)

    # A camera centre, put in the file's CRS the way the points are and taken back to WGS84,
    # sits from its EXIF GPS exactly at the residual report.json gives for it.
    frame = crs_mod.Frame.for_origin(origin)
    per_image = report["georegistration"]["per_image"]
    xy_lo = np.array([cloud.header.x_min, cloud.header.y_min])
    xy_hi = np.array([cloud.header.x_max, cloud.header.y_max])
    for name in CALITERRA_SUBSET:
        centre = rec.find_image_with_name(name).projection_center()
        x, y, z = frame.enu_to_map(centre)[0]
        assert np.all(xy_lo - 50 < [x, y]) and np.all([x, y] < xy_hi + 50)  # over the ground
        clon, clat = to_wgs.transform(x, y)
        gps = exif.read_gps(caliterra_recon["images"] / name)
        h = crs_mod.horizontal_distance_m((clat, clon), gps)
        assert h <= per_image[name]["horizontal_m"] + 0.01
        assert h == pytest.approx(per_image[name]["horizontal_m"], abs=0.01)
        assert abs(z - gps[2]) == pytest.approx(per_image[name]["vertical_m"], abs=0.01)


@needs_data
def test_export_command_other_crs(out, tmp_path):
    copy = copy_outputs(out, tmp_path / "o")
    assert cli.main(["export", str(copy), "--crs", "EPSG:2277"]) == 0
    cloud = laspy.read(_cloud(copy))
    assert cloud.header.parse_crs().to_epsg() == 2277
    o = json.loads((copy / "report.json").read_text())["georegistration"]["origin"]
    back = crs_mod.Frame.for_origin((o["lat"], o["lon"], o["alt"]), "EPSG:2277")
    rec = pycolmap.Reconstruction(str(copy / "sparse" / "0"))
    xyz = np.column_stack([cloud.x, cloud.y, cloud.z])
    model = np.array([rec.points3D[int(i)].xyz for i in np.asarray(cloud.point3d_id)])
    np.testing.assert_allclose(back.lla_to_enu(back.map_to_lla(xyz)), model, atol=3 * MM)
    # the CRS asked for is kept for the next export (e.g. a re-run of reconstruct)
    assert json.loads((copy / "export.json").read_text())["crs_requested"] == "EPSG:2277"
    export.write_all(copy, strict=True)
    assert laspy.read(_cloud(copy)).header.parse_crs().to_epsg() == 2277


@needs_data
def test_export_command_errors_are_one_line(tmp_path, capsys):
    assert cli.main(["export", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli.main(["export", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "report.json" in err and "Traceback" not in err


@needs_data
def test_geojson_and_kml_list_every_photo_with_why(out, tmp_path, caliterra_recon, report):
    # One photo more in the folder than was reconstructed: listed, unregistered, with why.
    images = tmp_path / "images"
    shutil.copytree(caliterra_recon["images"], images)
    shutil.copy(CALITERRA / "IMG_9420.jpg", images / "IMG_9420.jpg")
    copy = copy_outputs(out, tmp_path / "o")
    export.write_all(copy, image_dir=images, strict=True)
    names = CALITERRA_SUBSET + ["IMG_9420.jpg"]

    fc = json.loads((copy / "cameras.geojson").read_text())
    assert fc["type"] == "FeatureCollection" and fc["map_crs"] == "EPSG:32614"
    feats = {f["properties"]["name"]: f for f in fc["features"]}
    assert sorted(feats) == sorted(names)
    per_image = report["georegistration"]["per_image"]
    for n in CALITERRA_SUBSET:
        f = feats[n]
        assert f["properties"]["registered"] is True and f["properties"]["why"] is None
        assert f["properties"]["position_source"] == "camera"
        lon, lat, _ = f["geometry"]["coordinates"]
        gps = exif.read_gps(images / n)
        assert (f["properties"]["gps_lat"], f["properties"]["gps_lon"]) == pytest.approx(gps[:2])
        assert crs_mod.horizontal_distance_m((lat, lon), gps) == pytest.approx(
            per_image[n]["horizontal_m"], abs=0.01)
        assert f["properties"]["verified_matches"] > 0 and f["properties"]["observations"] > 0
    extra = feats["IMG_9420.jpg"]
    assert extra["properties"]["registered"] is False
    assert "no features" in extra["properties"]["why"]
    assert extra["properties"]["position_source"] == "gps"
    gps = exif.read_gps(images / "IMG_9420.jpg")
    assert extra["geometry"]["coordinates"][:2] == pytest.approx([gps[1], gps[0]])

    ns = {"k": kml.KML_NS}
    root = ET.parse(copy / "cameras.kml").getroot()
    marks = root.findall(".//k:Folder[k:name='photos']/k:Placemark", ns)
    assert sorted(m.find("k:name", ns).text for m in marks) == sorted(names)
    for m in marks:
        data = {d.get("name"): d.find("k:value", ns).text
                for d in m.findall("k:ExtendedData/k:Data", ns)}
        registered = m.find("k:name", ns).text != "IMG_9420.jpg"
        assert data["registered"] == str(registered)
        assert ("why" in data) == (not registered)
        lon, lat, _ = map(float, m.find("k:Point/k:coordinates", ns).text.split(","))
        assert abs(lat - 30.17) < 0.01 and abs(lon + 98.09) < 0.01
    # the new photo is in the report's failed table too
    assert "IMG_9420.jpg" in (copy / "report.html").read_text()


class _Refs(HTMLParser):
    """Every URL a page would load or link (src, href, url(...) in style)."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []
        self.summary: dict[str, str] = {}
        self._key: str | None = None
        self.ids: set[str] = set()

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.urls += [v for k, v in attrs if k in ("src", "href", "srcset", "data") and v]
        self.ids.add(a.get("id") or "")
        self._key = a.get("data-key")

    def handle_data(self, data):
        if self._key:
            self.summary[self._key] = data
            self._key = None


@needs_data
def test_html_report_is_self_contained_and_has_the_summary(out, report):
    page = (out / "report.html").read_text()
    refs = _Refs()
    refs.feed(page)
    assert refs.urls, "no figures?"
    for url in refs.urls:
        assert not url.lower().startswith(("http:", "https:", "//", "ftp:")), url
    assert "http://" not in page and "https://" not in page   # no CDN, no font, nothing
    assert "<script src" not in page and "@import" not in page
    assert sum(u.startswith("data:image/png;base64,") for u in refs.urls) >= 4
    assert {"viewer", "viewer-data"} <= refs.ids
    expected = {key: value for key, _, value in html_report.summary(
        survey.load(out, None))}
    assert refs.summary == expected
    assert refs.summary["images"] == str(report["images"]) == "8"
    assert refs.summary["registered"] == str(report["registered"])
    assert refs.summary["points3D"] == str(report["points3D"])
    assert refs.summary["mean_reprojection_error_px"] == \
        f"{report['mean_reprojection_error_px']:.3f} px"
    assert refs.summary["gps_horizontal_median"] == \
        f"{report['gps_residuals']['horizontal_m']['median']:.2f} m"
    for stage in ("extract", "match", "map", "georef"):
        assert f"<td>{stage}</td>" in page
    data = json.loads(page.split('id="viewer-data">', 1)[1].split("</script>", 1)[0])
    # every point over the survey, none of the few far, poorly triangulated ones
    pts = np.array(data["points"]).reshape(-1, 3)
    cams = np.array([c[:3] for c in data["cameras"]])
    gps = np.array([g[:3] for g in data["gps"]])
    assert len(gps) == 8
    lo, hi = focus_box(np.concatenate([cams, gps]))
    assert len(data["cameras"]) == 8 and 0.9 * report["points3D"] <= len(pts) <= report["points3D"]
    assert np.all((pts[:, :2] >= lo) & (pts[:, :2] <= hi))


def test_focus_box_frames_the_cameras_not_the_outliers():
    cams = np.array([[0.0, 0.0, 100.0], [200.0, 100.0, 100.0]])
    lo, hi = focus_box(cams)
    assert np.allclose(lo, [-50, -50]) and np.allclose(hi, [250, 150])   # a quarter of 200 m
    pts = np.array([[10.0, 10.0, 0.0], [240.0, 140.0, 0.0], [-900.0, 20.0, 0.0]])
    assert in_box(pts, (lo, hi)).tolist() == [True, True, False]
    assert focus_box(np.empty((0, 3))) is None and in_box(pts, None).all()


def test_height_mask_drops_points_far_below_the_ground():
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(0, 100, (500, 2)), rng.normal(0, 2, 500)]
    far = np.array([[50.0, 50.0, -400.0], [50.0, 50.0, 900.0]])
    cams = np.array([[50.0, 50.0, 80.0]])
    keep = height_mask(np.concatenate([ground, far]), cams)
    assert keep[:500].all() and not keep[500:].any()
    assert height_mask(np.empty((0, 3)), cams).shape == (0,)


@needs_data
@pytest.mark.skipif(load_pipeline("screenshot_report").find_browser() is None,
                    reason="no Chromium installed")
def test_html_report_renders_offline_in_chromium(out, tmp_path):
    import cv2

    shot = load_pipeline("screenshot_report").screenshot(
        out / "report.html", tmp_path / "shot.png", width=1000, height=6000)
    img = cv2.imread(str(shot))
    assert img.shape[:2] == (6000, 1000)  # tall enough for the verdict and orthophoto above the viewer
    assert img.std() > 20                       # not a blank page
    # The 3D viewer drew: its canvas (rows mostly of its background, 250 grey; 520 px tall)
    # holds the sparse points in many photo colours, not an empty box.
    bg = np.all(img == 250, axis=2)
    rows = np.nonzero(bg.mean(axis=1) > 0.3)[0]
    assert len(rows) > 400, "no viewer canvas on the page"
    cols = np.nonzero(bg[rows].mean(axis=0) > 0.3)[0]
    canvas = img[rows.min():rows.max() + 1, cols.min():cols.max() + 1].reshape(-1, 3)
    assert len(np.unique(canvas, axis=0)) > 300


@needs_data
def test_las_without_compressor_and_laz_with_it(out, tmp_path):
    copy = copy_outputs(out, tmp_path / "o")
    s = survey.load(copy, None)
    path = las.write(s, compress=False)
    assert path.name == "points.las" and not (copy / "points.laz").exists()
    plain = laspy.read(path)
    assert not plain.header.are_points_compressed
    las_size = path.stat().st_size
    if not las.laz_available():
        pytest.skip("no LAZ backend (lazrs / laszip) installed")
    path = las.write(s, compress=True)
    assert path.name == "points.laz" and not (copy / "points.las").exists()
    packed = laspy.read(path)
    assert packed.header.are_points_compressed
    assert path.stat().st_size < 0.6 * las_size
    np.testing.assert_array_equal(packed.x, plain.x)
    np.testing.assert_array_equal(packed.point3d_id, plain.point3d_id)


@needs_data
def test_model_without_georegistration_exports_no_cloud(out, tmp_path):
    copy = copy_outputs(out, tmp_path / "o")
    assert "local ENU at" in figures._top_view_title(survey.load(copy))
    rep = json.loads((copy / "report.json").read_text())
    rep["georegistration"] = {"registered": False, "reason": "no image has GPS",
                              "num_images_with_gps": 0}
    rep["gps_residuals"] = {}
    (copy / "report.json").write_text(json.dumps(rep))
    (copy / "export.json").unlink()
    written = export.write_all(copy, strict=True)
    assert [p.name for p in written] == ["cameras.geojson", "cameras.kml", "overview.png",
                                         "report.html"]
    assert (copy / "overview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "not geo-registered" in figures._top_view_title(survey.load(copy))
    assert not (copy / "points.las").exists() and not (copy / "points.laz").exists()
    fc = json.loads((copy / "cameras.geojson").read_text())
    assert len(fc["features"]) == 8 and all(f["geometry"] is None for f in fc["features"])
    assert all(f["properties"]["registered"] for f in fc["features"])
    assert "Not geo-registered: no image has GPS" in (copy / "report.html").read_text()


@needs_data
def test_a_failing_export_does_not_lose_the_run(out, tmp_path, monkeypatch, caplog):
    copy = copy_outputs(out, tmp_path / "o")

    def broken(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(export.kml, "build", broken)
    with caplog.at_level("INFO"):
        written = export.write_all(copy)      # as reconstruct calls it: logs, goes on
    assert "cameras.kml" not in [p.name for p in written]
    assert {"cameras.geojson", "report.html"} <= {p.name for p in written}
    assert "cameras (KML) failed" in caplog.text and "disk on fire" in caplog.text
    # ...and ends with the list of outputs in the folder
    listed = caplog.text.split("[outputs]", 1)[1]
    for name in ("sparse/0/", "cameras.geojson", "report.json", "report.html", "database.db"):
        assert name in listed, name
    with pytest.raises(RuntimeError, match="disk on fire"):
        export.write_all(copy, strict=True)


@needs_data
def test_an_output_a_broken_model_does_not_allow_is_one_line(out, tmp_path, monkeypatch, caplog):
    """A tilted or upside-down model has no photo looking at the ground: the surface model is
    skipped with its reason on one line (no traceback), the other outputs are written."""
    from drkf_sfm.errors import NotBuildable

    copy = copy_outputs(out, tmp_path / "o")

    def no_ground(*args, **kwargs):
        raise NotBuildable("no photo looks at the ground")

    monkeypatch.setattr(export.dsm, "build", no_ground)
    with caplog.at_level("INFO"):
        written = export.write_all(copy, ortho=True)
    assert "orthophoto.tif" not in [p.name for p in written] and "report.html" in [p.name for p in written]
    assert "no photo looks at the ground" in caplog.text and "Traceback" not in caplog.text


@needs_data
def test_a_fix_without_altitude_gets_georefs_fill(out, caliterra_recon, monkeypatch):
    real = exif.read_gps

    def no_alt(path):
        g = real(path)
        return (g[0], g[1], None) if Path(path).name == CALITERRA_SUBSET[0] else g

    monkeypatch.setattr(survey.exif, "read_gps", no_alt)
    s = survey.load(out, caliterra_recon["images"])
    alts = [real(caliterra_recon["images"] / n)[2] for n in CALITERRA_SUBSET[1:]]
    p = s.photos[0]
    assert p.name == CALITERRA_SUBSET[0] and not p.gps_alt_known
    assert p.gps[2] == pytest.approx(float(np.median(alts)))
    props = geojson.properties(p, s)
    assert props["gps_alt_m"] is None and props["gps_lat"] == pytest.approx(p.gps[0])
    assert kml.build(s) is not None and html_report.build(s)


def test_diagnosis_groups_the_left_out_photos_by_reason(tmp_path):
    from drkf_sfm.export.survey import Photo, Survey, diagnosis

    photos = [Photo("a.jpg", registered=True), Photo("b.jpg", registered=True),
              Photo("c.jpg", why="no verified matches with any other photo (no overlap, ...)"),
              Photo("d.jpg", why="no verified matches with any other photo (no overlap, ...)"),
              Photo("e.jpg", why="no features: the photo could not be read")]
    line = diagnosis(Survey(tmp_path, None, {}, None, None, photos))
    assert line.startswith("2 of 5 photos registered; not registered: 2 no verified matches with any "
                           "other photo; 1 no features")
    assert diagnosis(Survey(tmp_path, None, {}, None, None, photos[:2])) == "2 of 2 photos registered"


def test_report_json_says_why_photos_were_left_out(caliterra_recon):
    report = json.loads((caliterra_recon["out"] / "report.json").read_text())
    assert report["diagnosis"].startswith(f"{report['registered']} of ")
    assert set(report.get("unregistered_images", [])) <= set(report["left_out"])
    assert len(report["left_out"]) == report["images"] - report["registered"]
