"""GeoTIFF / COG writer: exact round trips, valid COGs with overviews, CRS and local frames,
atomic writes."""

import json
import os

import numpy as np
import pytest
import rasterio
from rasterio.crs import CRS
from rasterio.enums import ColorInterp
from rasterio.transform import Affine

from pipeline.io import geotiff
from pipeline.image_io import write_png
from pipeline.io.geotiff import is_valid_cog, read_raster, write_cog
from tiling.raster import RasterGrid

UTM_GRID = RasterGrid(0.1, 5_000_001, 50_000_091, width=300, height=200)  # x ~ 5e5, y ~ 5e6


def _dsm(grid: RasterGrid, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    dsm = rng.normal(250.0, 5.0, grid.shape).astype(np.float32)
    dsm[rng.random(grid.shape) < 0.1] = np.nan
    dsm[:20, :30] = np.nan
    return dsm


def test_float_dsm_round_trips_exactly_with_nan_as_nodata(tmp_path):
    dsm = _dsm(UTM_GRID)
    path = tmp_path / "dsm.tif"
    write_cog(path, dsm, UTM_GRID, "EPSG:32632", tags={"D2HC_GROUND": json.dumps([[1, 0], [0, 1]])},
              band_names=["height_m"])
    data, grid, crs_wkt, tags = read_raster(path)
    assert data.dtype == np.float32 and data.shape == UTM_GRID.shape
    np.testing.assert_array_equal(data, dsm)  # NaN where NaN, every value bit for bit
    assert grid == UTM_GRID and grid.transform() == UTM_GRID.transform()
    assert CRS.from_wkt(crs_wkt).to_epsg() == 32632
    assert tags == {"D2HC_GROUND": "[[1, 0], [0, 1]]", "D2HC_FRAME": "crs"}
    with rasterio.open(path) as src:  # what other GIS tools see
        assert src.nodata == -9999.0 and src.descriptions == ("height_m",)
        assert (src.read(1) == -9999.0).sum() == np.isnan(dsm).sum()
    assert is_valid_cog(path)
    assert os.listdir(tmp_path) == ["dsm.tif"]


def test_missing_cells_may_come_as_nan_or_as_the_nodata_value(tmp_path):
    dsm = _dsm(UTM_GRID, seed=3)
    write_cog(tmp_path / "nan.tif", dsm, UTM_GRID, None)
    write_cog(tmp_path / "sentinel.tif", np.where(np.isnan(dsm), -9999.0, dsm).astype(np.float32),
              UTM_GRID, None, nodata=-9999.0)
    np.testing.assert_array_equal(read_raster(tmp_path / "sentinel.tif")[0], dsm)
    np.testing.assert_array_equal(read_raster(tmp_path / "nan.tif")[0], dsm)
    write_cog(tmp_path / "nan_nodata.tif", dsm, UTM_GRID, None, nodata=float("nan"))
    with rasterio.open(tmp_path / "nan_nodata.tif") as src:
        assert np.isnan(src.nodata)
    np.testing.assert_array_equal(read_raster(tmp_path / "nan_nodata.tif")[0], dsm)


def test_rgba_ortho_round_trips_exactly_as_rgb_with_alpha(tmp_path):
    rng = np.random.default_rng(1)
    rgba = rng.integers(0, 256, (4, *UTM_GRID.shape), dtype=np.uint8)
    rgba[3] = 255
    rgba[3, 50:80, :] = 0
    path = tmp_path / "ortho.tif"
    write_cog(path, rgba, UTM_GRID, "EPSG:32632", overview_resampling="nearest")
    data, grid, _, _ = read_raster(path)
    np.testing.assert_array_equal(data, rgba)
    assert grid == UTM_GRID
    with rasterio.open(path) as src:
        assert src.colorinterp == (ColorInterp.red, ColorInterp.green, ColorInterp.blue,
                                   ColorInterp.alpha)
        assert src.nodata is None
        assert rasterio.enums.MaskFlags.alpha in src.mask_flag_enums[0]
    assert is_valid_cog(path)


def test_a_large_raster_gets_internal_overviews_and_tiles(tmp_path):
    grid = RasterGrid(0.5, 1_000_000, 10_001_024, width=1024, height=1024)
    dsm = _dsm(grid, seed=2)
    path = tmp_path / "big.tif"
    write_cog(path, dsm, grid, None)
    with rasterio.open(path) as src:
        assert src.overviews(1) == [2]
        assert src.block_shapes[0] == (512, 512)
        assert src.compression.name.lower() == "deflate"
        low = src.read(1, out_shape=(512, 512))
    assert (low[:10, :15] == -9999.0).all()  # a wholly missing 2x2 block stays missing
    assert is_valid_cog(path)
    assert os.listdir(tmp_path) == ["big.tif"]


def test_without_a_crs_the_file_has_none_and_says_local(tmp_path):
    path = tmp_path / "local.tif"
    grid = RasterGrid(0.25, -40, 13, width=64, height=48)
    write_cog(path, _dsm(grid), grid, None, tags={"NOTE": "local frame"})
    data, back, crs_wkt, tags = read_raster(path)
    assert crs_wkt is None and back == grid
    assert tags == {"NOTE": "local frame", "D2HC_FRAME": "local"}
    with rasterio.open(path) as src:  # GDAL opens it, with the geotransform and no CRS
        assert src.crs is None and src.transform == grid.transform()
    assert is_valid_cog(path)


def test_a_plain_tiff_is_not_reported_as_cog(tmp_path):
    path = tmp_path / "striped.tif"
    grid = RasterGrid(1.0, 0, 1024, width=1024, height=1024)
    with rasterio.open(path, "w", driver="GTiff", width=1024, height=1024, count=1,
                       dtype="float32", transform=grid.transform()) as dst:
        dst.write(np.zeros((1, 1024, 1024), np.float32))
    assert not is_valid_cog(path)
    with pytest.raises(FileNotFoundError):
        is_valid_cog(tmp_path / "missing.tif")


def test_read_raster_refuses_rotated_or_off_lattice_transforms(tmp_path):
    rotated = tmp_path / "rotated.tif"
    off_lattice = tmp_path / "off.tif"
    for path, transform in [(rotated, Affine(0.1, 0.02, 500000.0, 0.0, -0.1, 5e6)),
                            (off_lattice, Affine(0.1, 0.0, 500000.03, 0.0, -0.1, 5e6))]:
        with rasterio.open(path, "w", driver="GTiff", width=4, height=4, count=1,
                           dtype="uint8", transform=transform) as dst:
            dst.write(np.zeros((1, 4, 4), np.uint8))
    decimal = tmp_path / "decimal.tif"  # origin written as a rounded decimal by another tool
    with rasterio.open(decimal, "w", driver="GTiff", width=4, height=4, count=1, dtype="uint8",
                       transform=Affine(0.1, 0.0, 500000.1, 0.0, -0.1, 5000000.3)) as dst:
        dst.write(np.zeros((1, 4, 4), np.uint8))
    assert read_raster(decimal)[1] == RasterGrid(0.1, 5_000_001, 50_000_003, width=4, height=4)
    with pytest.raises(ValueError, match="rotated.tif.*north-up"):
        read_raster(rotated)
    with pytest.raises(ValueError, match="off.tif.*lattice"):
        read_raster(off_lattice)


def test_bad_inputs_are_refused_before_anything_is_written(tmp_path):
    path = tmp_path / "x.tif"
    dsm = _dsm(UTM_GRID)
    with pytest.raises(ValueError, match="shape"):
        write_cog(path, dsm[:10], UTM_GRID, None)
    with pytest.raises(ValueError, match="alpha band"):
        write_cog(path, np.zeros(UTM_GRID.shape, np.uint8), UTM_GRID, None, nodata=0)
    with pytest.raises(ValueError, match="set by the writer"):
        write_cog(path, dsm, UTM_GRID, None, tags={"D2HC_FRAME": "crs"})
    with pytest.raises(ValueError, match="must be a string"):
        write_cog(path, dsm, UTM_GRID, None, tags={"N": 3})
    with pytest.raises(ValueError, match="CRS"):
        write_cog(path, dsm, UTM_GRID, "EPSG:not-a-code")
    assert os.listdir(tmp_path) == []


def test_a_failed_write_leaves_no_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    path = tmp_path / "dsm.tif"
    old = _dsm(UTM_GRID, seed=5)
    write_cog(path, old, UTM_GRID, None)

    def fail(*args, **kwargs):
        raise OSError("disk full")

    # fail while GDAL writes the bands into the staged GeoTIFF
    monkeypatch.setattr(rasterio.io.DatasetWriter, "write", fail)
    with pytest.raises(OSError, match="disk full"):
        write_cog(path, _dsm(UTM_GRID, seed=6), UTM_GRID, None)
    monkeypatch.undo()
    # fail while the COG driver copies the staged GeoTIFF
    monkeypatch.setattr(geotiff.rasterio.shutil, "copy", fail)
    with pytest.raises(OSError, match="disk full"):
        write_cog(path, _dsm(UTM_GRID, seed=6), UTM_GRID, None)
    monkeypatch.undo()
    # fail at the final rename, when the staged file is complete
    monkeypatch.setattr(geotiff.os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_cog(path, _dsm(UTM_GRID, seed=7), UTM_GRID, None)
    with pytest.raises(OSError, match="disk full"):
        write_cog(tmp_path / "new.tif", old, UTM_GRID, None)
    monkeypatch.undo()
    assert os.listdir(tmp_path) == ["dsm.tif"]
    np.testing.assert_array_equal(read_raster(path)[0], old)


def test_write_png_writes_rgb_in_rgb_order(tmp_path):
    import cv2

    rgb = np.zeros((8, 10, 3), np.uint8)
    rgb[..., 0] = 200  # red
    write_png(tmp_path / "p.png", rgb)
    bgr = cv2.imread(str(tmp_path / "p.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(bgr[..., ::-1], rgb)
    gray = np.arange(80, dtype=np.uint8).reshape(8, 10)
    write_png(tmp_path / "g.png", gray)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "g.png"), cv2.IMREAD_UNCHANGED), gray)
    with pytest.raises(ValueError, match="uint8"):
        write_png(tmp_path / "f.png", gray.astype(np.float32))
    assert sorted(os.listdir(tmp_path)) == ["g.png", "p.png"]
