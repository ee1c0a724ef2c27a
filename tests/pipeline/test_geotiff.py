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


# --- windowed mosaics: tile blocks on disk -> COG, .npy and preview, one window at a time ------

MOSAIC_GRID = RasterGrid(0.5, 1000, 9000, width=1100, height=1300)
TILE = (300, 250)                      # tile block rows, columns: not aligned to the windows


def _tile_set(tmp_path, product: str, full: dict) -> list:
    """Blocks of ``full``'s arrays cut into TILE pieces, saved as the tile tasks save them."""
    from pipeline.stages.rasters import save_block

    paths = []
    for r in range(0, MOSAIC_GRID.height, TILE[0]):
        for c in range(0, MOSAIC_GRID.width, TILE[1]):
            name = f"rasters/{product}/t_{r}_{c}.npz"
            path = tmp_path / name
            save_block(tmp_path, name, row=r, col=c, **{k: v[r:r + TILE[0], c:c + TILE[1]]
                                              for k, v in full.items()})
            paths.append(path)
    return paths


def _heights() -> np.ndarray:
    """Smooth heights with single missing cells, 3 x 3 holes (some across the 512-cell window
    edges and the tile edges) and two holes too large to fill."""
    rng = np.random.default_rng(3)
    rows, cols = np.mgrid[0:MOSAIC_GRID.height, 0:MOSAIC_GRID.width]
    heights = (30 + 4 * np.sin(cols / 40.0) + 3 * np.cos(rows / 25.0)).astype(np.float32)
    heights[rng.random(heights.shape) < 0.02] = np.nan
    for r, c in [(510, 100), (100, 510), (511, 511), (1023, 700), (299, 249), (700, 1022)]:
        heights[r:r + 3, c:c + 3] = np.nan
    heights[505:520, 200:215] = np.nan                  # 225 cells across a window edge
    heights[900:1000, 900:1000] = np.nan
    return heights


def _windowed_budget():
    """A budget far below the whole raster's DSM arrays, so the mosaic takes several windows."""
    from pipeline.stages.dsm import DSM_BYTES_PER_CELL
    from pipeline.stages.rasters import MosaicBudget

    budget = MosaicBudget(16)
    assert MOSAIC_GRID.width * MOSAIC_GRID.height * DSM_BYTES_PER_CELL > 4 * 16 * 2 ** 20
    return budget


def test_a_dsm_larger_than_its_memory_is_written_in_windows_equal_to_the_whole_raster(
        tmp_path, monkeypatch):
    import cv2

    from fusion.dsm import fill_holes, hillshade
    from pipeline.io.raster_blocks import TileBlocks
    from pipeline.run_folder import raster_products
    from pipeline.stages.dsm import write_dsm_mosaic

    heights = _heights()
    paths = _tile_set(tmp_path, "dsm", {"heights": heights,
                                        "counts": np.isfinite(heights).astype(np.int32)})
    read_windows = []
    original = TileBlocks.read
    monkeypatch.setattr(TileBlocks, "read",
                        lambda self, w: read_windows.append(w) or original(self, w))
    blocks = TileBlocks(paths, {"heights": (np.nan, np.float32, ())}, 2 ** 20)
    counts = write_dsm_mosaic(tuple(raster_products(tmp_path, "dsm")), blocks, MOSAIC_GRID, 64,
                              "EPSG:32632",
                              {"D2HC_PRODUCT": "dsm"}, _windowed_budget())
    assert len(read_windows) == 9 and max(w.height * w.width for w in read_windows) < \
        heights.size / 2

    filled = fill_holes(heights, 64)                 # the whole-raster reference
    assert np.isfinite(filled[510:513, 100:103]).all()      # small, across a window edge
    assert np.isnan(filled[505:520, 200:215]).all()         # too large, across a window edge
    dsm, grid, _, _ = read_raster(tmp_path / "dsm.tif")
    assert grid == MOSAIC_GRID and is_valid_cog(tmp_path / "dsm.tif")
    np.testing.assert_array_equal(dsm, filled)
    reference = tmp_path / "reference.npy"
    np.save(reference, filled)
    assert (tmp_path / "rasters" / "dsm_filled.npy").read_bytes() == reference.read_bytes()
    shade = cv2.imread(str(tmp_path / "dsm_hillshade.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(shade, hillshade(filled, MOSAIC_GRID.cell_m))
    assert counts == {"cells": int(np.isfinite(filled).sum()),
                      "filled_cells": int(np.isfinite(filled).sum() - np.isfinite(heights).sum())}


def test_an_orthophoto_larger_than_its_memory_is_written_in_windows_equal_to_its_blocks(
        tmp_path):
    from pipeline.io.raster_blocks import TileBlocks
    from pipeline.run_folder import raster_products
    from pipeline.stages.ortho import write_ortho_mosaic

    rng = np.random.default_rng(4)
    rgba = rng.integers(0, 256, (*MOSAIC_GRID.shape, 4), dtype=np.uint8)
    rgba[..., 3] = np.where(rng.random(MOSAIC_GRID.shape) < 0.1, 0, 255)
    views = rng.integers(0, 9, MOSAIC_GRID.shape).astype(np.uint16)
    paths = _tile_set(tmp_path, "ortho", {"rgba": rgba, "num_views": views})
    paths.append(tmp_path / "rasters" / "ortho" / "empty.npz")    # a tile without cells
    np.savez(paths[-1], row=0, col=0, rgba=np.zeros((0, 0, 4), np.uint8),
             num_views=np.zeros((0, 0), np.uint16))
    blocks = TileBlocks(paths, {"rgba": (0, np.uint8, (4,)), "num_views": (0, np.uint16, ())},
                        2 ** 20)
    counts = write_ortho_mosaic(tuple(raster_products(tmp_path, "ortho")), blocks, MOSAIC_GRID,
                                None, {"D2HC_PRODUCT": "ortho"}, _windowed_budget())
    written, grid, _, _ = read_raster(tmp_path / "ortho.tif")
    assert grid == MOSAIC_GRID and is_valid_cog(tmp_path / "ortho.tif")
    np.testing.assert_array_equal(written, np.moveaxis(rgba, -1, 0))
    np.testing.assert_array_equal(np.load(tmp_path / "rasters" / "coverage.npy"), views)
    assert counts == {"cells": int((rgba[..., 3] > 0).sum())}


def test_a_large_rasters_preview_is_the_block_mean_of_its_cells_built_per_window():
    from pipeline.stages.rasters import PREVIEW_MAX_PX, Preview
    from tiling.windows import raster_windows

    shape = (2 * PREVIEW_MAX_PX + 5, 700)                 # factor 3, partial blocks at the ends
    image = np.random.default_rng(5).integers(0, 256, (*shape, 4), dtype=np.uint8)
    preview = Preview(shape, (4,))
    for window in raster_windows(shape, 512):
        preview.add(image[window.slices()], window)
    f = 3
    pad = np.zeros((-(-shape[0] // f) * f, -(-shape[1] // f) * f, 4), np.float64)
    count = np.zeros(pad.shape[:2])
    pad[:shape[0], :shape[1]], count[:shape[0], :shape[1]] = image, 1
    sums = pad.reshape(pad.shape[0] // f, f, pad.shape[1] // f, f, 4).sum(axis=(1, 3))
    cells = count.reshape(count.shape[0] // f, f, count.shape[1] // f, f).sum(axis=(1, 3))
    expected = np.floor(sums / cells[..., None] + 0.5).astype(np.uint8)
    result = preview.image()
    assert result.shape == (1367, 234, 4) and max(result.shape[:2]) <= PREVIEW_MAX_PX
    np.testing.assert_array_equal(result, expected)
