"""Real drone photos end to end: ``d2hc sfm`` on 12 photos of the CC0 caliterra survey
(tests/data/caliterra, 480x360 with their EXIF), then ``d2hc run`` on its workspace: every photo
registered, the model georeferenced from the photos' GPS into their UTM zone (14N), the products
there, and the depth maps agreeing with the SfM tie points."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.io.geotiff import read_raster
from pipeline.io.las import read_las
from pipeline.georef import lonlat_to_crs
from pipeline.sfm import SfmOptions, read_georeference, run_sfm
from pipeline.sfm.photos import scan_photos

PHOTOS = Path(__file__).resolve().parents[1] / "data" / "caliterra" / "photos"
RUN = ["--scheduler", "synchronous", "--no-progress", "--set", "model.estimator=planesweep",
       "--set", "model.depth.num_depths=24", "--set", "scene.max_size_px=160",
       "--set", "model.torch_threads=1"]


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    """(workspace, SfmResult, run folder) of the caliterra subset."""
    base = tmp_path_factory.mktemp("caliterra")
    result = run_sfm(PHOTOS, base / "ws", SfmOptions(max_size_px=480))
    assert main(["run", str(base / "ws"), str(base / "out"), *RUN]) == 0
    return base / "ws", result, base / "out"


def _gps_utm() -> np.ndarray:
    photos = scan_photos(PHOTOS).photos
    return lonlat_to_crs([p.lon_deg for p in photos], [p.lat_deg for p in photos],
                         [p.alt_m for p in photos], "EPSG:32614")


def test_every_photo_registers_in_the_photos_utm_zone(survey):
    workspace, result, _ = survey
    assert len(result.registered) == 12 and not result.left_out
    assert result.mean_reprojection_error_px < 1.0
    # the lens refined after mapping: the same decentred lens as on 40 photos at 1600 px
    # (principal point +8 / +6 px of 480 from the centre, p2 0.006)
    lens = result.lens_refinement
    assert lens["kept"] and result.cameras[0]["model"] == "OPENCV"
    assert lens["reprojection_px"][1] < lens["reprojection_px"][0]
    fx, fy, cx, cy, k1, k2, p1, p2 = result.cameras[0]["params"]
    assert 244 < cx < 252 and 182 < cy < 190 and 0.003 < p2 < 0.009
    georef = read_georeference(workspace)
    assert georef.crs == "EPSG:32614" and georef.offset.tolist() == [587000.0, 3338000.0, 0.0]
    r = result.georeference["gps_residuals"]
    # this 2014 compact camera's GPS jumps 5-25 m between photos 10 m apart along a straight
    # line, and its altitude climbs 20 m while the model's flight stays level; its fixes lag
    # the shutter (found: 2.5 s here, 2.75 s on the survey's first 40 photos at 1600 px).
    # Measured 5.5 m horizontal RMS (CE90 7.0 m);
    # 8.5 m (11.8 m) without the lag, 10.7 m (19.5 m) with a fit to RANSAC inliers only
    assert r["num"] == 12 and r["rms_horizontal_m"] < 8.0 and r["ce90_m"] < 12.0
    assert 1.5 <= result.georeference["gps_lag_s"] <= 3.5


def test_a_rerun_reuses_the_workspace(survey):
    workspace, first, _ = survey
    before = (workspace / "sparse" / "0" / "images.bin").stat().st_mtime_ns
    again = run_sfm(PHOTOS, workspace, SfmOptions(max_size_px=480))
    assert again.reused and not first.reused and again.registered == first.registered
    assert (workspace / "sparse" / "0" / "images.bin").stat().st_mtime_ns == before


def test_the_products_lie_where_the_photos_were_taken(survey):
    _, _, out = survey
    gps = _gps_utm()
    dsm, grid, crs, _ = read_raster(out / "dsm.tif")
    assert "UTM zone 14N" in crs
    centre = np.array([grid.col0 + grid.width / 2, grid.row0 - grid.height / 2]) * grid.cell_m
    assert np.linalg.norm(centre - gps[:, :2].mean(axis=0)) < 60.0      # a ~100 m block
    las = read_las(out / "merged.laz")
    import pyproj
    assert pyproj.CRS.from_wkt(las["crs_wkt"]).to_epsg() == 32614
    median = np.median(las["points"], axis=0)
    assert np.linalg.norm(median[:2] - gps[:, :2].mean(axis=0)) < 60.0
    assert 250.0 < median[2] < gps[:, 2].min()                          # ground below the cameras
    page = (out / "report.html").read_text()
    assert "<td>photos registered</td><td class=\"num\">12 of 12</td>" in page
    assert "EPSG:32614" in page and (out / "report_files" / "sfm_cameras.png").is_file()
    assert "<td>lens refinement</td>" in page and "kept: OPENCV and the principal point" in page


def test_the_depth_maps_reproduce_the_tie_points(survey, capsys):
    _, _, out = survey
    capsys.readouterr()
    assert main(["eval", "--tiepoints", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)["tiepoints"]
    overall = result["overall"]
    # the plane sweep at 160x120 with 24 depths (about 1 % of depth per step here), on the lens
    # refined after mapping (OPENCV with the principal point): measured 0.28 within 0.25 %,
    # 0.89 within 1 % (0.26 / 0.85 on the mapped SIMPLE_RADIAL lens), every tie point with a
    # depth
    depth = overall["depth"]
    assert depth["share_with_depth"] > 0.99
    assert depth["within_1pct"] > 0.8 and depth["within_0.25pct"] > 0.2
    # the tie points' own error, from SfM's residuals at 480 px (measured: 0.23 px, a median
    # depth sd of 0.14 %): what an exact depth map would score (0.86 within 0.25 %), above the
    # plane sweep's shares
    noise = result["tie_point_noise"]
    assert 0.05 < noise["sigma_px"] < 1.0
    for key, ceiling in noise["exact_maps"].items():
        assert depth[key] < ceiling <= 1.0
