"""Tile grid: cores partition the plane exactly, ids are stable, sizes follow the point target."""

import numpy as np
import pytest

from tiling.ground import GroundFrame
from tiling.grid import TileGrid, TilingConfig, plan_tile_grid, tile_size_for_target

IDENTITY = GroundFrame(np.eye(3), np.zeros(3))


def _tilted_frame():
    angle = 0.4
    Rz = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    return GroundFrame(Rx @ Rz, np.array([100.0, -50.0, 7.0]))


def test_points_on_core_borders_belong_to_exactly_one_tile():
    grid = TileGrid(IDENTITY, (0.0, 0.0), 10.0, 3, 3)  # cells [0,10) [10,20) [20,30) both ways
    uv = np.array([[10.0, 20.0],    # inner corner: tile above and right of it, row 2 col 1
                   [0.0, 0.0],      # grid origin
                   [30.0, 30.0],    # outer corner: last tile (outer cores are unbounded)
                   [-5.0, 35.0],    # outside the nominal extent: row 2 col 0
                   [19.999999, 9.999999],
                   [20.0, 10.0],
                   [1e6, -1e6]])
    np.testing.assert_array_equal(grid.tile_of_uv(uv), [7, 0, 8, 6, 1, 5, 2])
    # the core rectangles agree, each point in exactly one half-open core
    cores = grid.core_bounds()
    inside = ((cores[None, :, 0] <= uv[:, None, 0]) & (uv[:, None, 0] < cores[None, :, 2])
              & (cores[None, :, 1] <= uv[:, None, 1]) & (uv[:, None, 1] < cores[None, :, 3]))
    np.testing.assert_array_equal(inside.sum(axis=1), 1)
    np.testing.assert_array_equal(inside.argmax(axis=1), grid.tile_of_uv(uv))
    assert grid.tile_of_uv(np.array([[np.nan, 1.0]]))[0] == -1


def test_random_points_fall_in_exactly_one_core_and_the_union_is_the_whole_set():
    rng = np.random.default_rng(0)
    frame = _tilted_frame()
    grid = TileGrid(frame, (-40.0, -25.0), 7.5, 6, 9, halo_m=2.0)
    uv = rng.uniform(-60, 60, size=(3000, 2))
    # a third of the points exactly on grid lines
    eu, ev = grid.edges()
    uv[:500, 0] = rng.choice(eu, 500)
    uv[500:1000, 1] = rng.choice(ev, 500)
    points = frame.to_world(np.column_stack([uv, rng.uniform(-30, 0, len(uv))]))
    masks = np.stack([grid.core_mask(t, points) for t in range(grid.num_tiles)])
    np.testing.assert_array_equal(masks.sum(axis=0), 1)
    selected = np.concatenate([np.flatnonzero(m) for m in masks])
    np.testing.assert_array_equal(np.sort(selected), np.arange(len(points)))
    # a core is inside its own halo
    for t in range(grid.num_tiles):
        assert grid.halo_mask(t, points[masks[t]]).all()


def test_tile_ids_are_printable_and_round_trip():
    grid = TileGrid(IDENTITY, (0.0, 0.0), 1.0, 5, 10)
    assert grid.tile_id(3 * 10 + 7) == "t_003_007"
    assert [grid.index_of_id(grid.tile_id(i)) for i in range(grid.num_tiles)] == list(range(50))
    assert TileGrid(IDENTITY, (0.0, 0.0), 1.0, 2, 1200).tile_id(1201) == "t_0001_0001"
    with pytest.raises(ValueError, match="outside"):
        grid.index_of_id("t_005_000")
    with pytest.raises(ValueError, match="expected"):
        grid.index_of_id("tile_3_7")
    again = TileGrid.from_dict(grid.to_dict())
    pts = np.random.default_rng(1).uniform(-2, 12, size=(100, 3))
    np.testing.assert_array_equal(again.tile_of_points(pts), grid.tile_of_points(pts))


def test_covering_grid_holds_the_bounds_and_is_centred():
    grid = TileGrid.covering(IDENTITY, (3.0, -4.0, 28.0, 5.0), 10.0, halo_m=1.0)
    assert (grid.num_rows, grid.num_cols) == (1, 3)
    eu, ev = grid.edges()
    np.testing.assert_allclose([eu[0], eu[-1], ev[0], ev[-1]], [0.5, 30.5, -4.5, 5.5])
    np.testing.assert_allclose(grid.halo_bounds()[1], [9.5, -np.inf, 21.5, np.inf])


def test_tile_size_from_target_points():
    square = np.array([[0.0, 0.0, 100.0, 100.0]])
    # 10,000 points on 100 x 100: density 1, so 100 points per tile needs 10 x 10 tiles
    assert tile_size_for_target([10_000], square, 100) == pytest.approx(10.0, rel=1e-12)
    # two views over the same area double the density (union of footprints, not the sum)
    assert tile_size_for_target([10_000, 10_000], np.repeat(square, 2, 0), 100) == \
        pytest.approx(np.sqrt(50.0), rel=1e-12)
    # two disjoint footprints keep the density
    apart = np.array([[0.0, 0.0, 100.0, 100.0], [200.0, 0.0, 300.0, 100.0]])
    assert tile_size_for_target([10_000, 10_000], apart, 100) == pytest.approx(10.0, rel=1e-3)
    # half-overlapping footprints: union 15,000 m^2
    half = np.array([[0.0, 0.0, 100.0, 100.0], [50.0, 0.0, 150.0, 100.0]])
    assert tile_size_for_target([10_000, 10_000], half, 100) == pytest.approx(np.sqrt(75.0), rel=2e-3)
    # monotone: a larger target gives larger tiles, more points give smaller ones
    sizes = [tile_size_for_target([10_000, 5_000], half, t) for t in (10, 100, 1000, 10_000)]
    assert np.all(np.diff(sizes) > 0)
    assert tile_size_for_target([20_000, 5_000], half, 100) < sizes[1]
    # empty views are ignored; no area at all is an error
    assert tile_size_for_target([10_000, 0], np.array([square[0], [np.nan] * 4]), 100) == pytest.approx(10.0)
    with pytest.raises(ValueError, match="cover no area"):
        tile_size_for_target([10], np.array([[0.0, 0.0, 0.0, 5.0]]), 100)


def test_planned_grid_holds_about_the_target_per_tile():
    rng = np.random.default_rng(2)
    # eight disjoint 100 x 100 footprints over 400 x 200, uniform points: constant density
    bounds = np.array([[a, b, a + 100, b + 100] for a in (0.0, 100.0, 200.0, 300.0) for b in (0.0, 100.0)])
    counts = np.full(len(bounds), 12_500)
    points_uv = np.concatenate([rng.uniform(b[:2], b[2:], size=(n, 2)) for b, n in zip(bounds, counts)])
    grid = plan_tile_grid(IDENTITY, TilingConfig(target_points_per_tile=2_000, halo_m=1.0), bounds, counts)
    assert grid.tile_size_m == pytest.approx(np.sqrt(2_000 / (100_000 / 80_000.0)), rel=1e-9)
    per_tile = np.bincount(grid.tile_of_uv(points_uv), minlength=grid.num_tiles)
    assert per_tile.sum() == counts.sum()
    cells = grid.nominal_bounds()
    interior = (cells[:, 0] >= 0) & (cells[:, 1] >= 0) & (cells[:, 2] <= 400) & (cells[:, 3] <= 200)
    assert interior.sum() >= 20
    assert per_tile[interior].mean() == pytest.approx(2_000, rel=0.05)


def test_overlapping_views_use_the_union_area():
    # 7 x 3 views of 100 x 100 with 50 % overlap cover exactly 400 x 200
    bounds = np.array([[a, b, a + 100, b + 100] for a in np.arange(0, 301, 50.0) for b in (0.0, 50.0, 100.0)])
    counts = np.full(len(bounds), 20_000)
    side = tile_size_for_target(counts, bounds, 5_000)
    assert counts.sum() / (400.0 * 200.0) * side ** 2 == pytest.approx(5_000, rel=1e-9)


def test_tiling_config_validation():
    with pytest.raises(ValueError, match="exactly one"):
        TilingConfig()
    with pytest.raises(ValueError, match="exactly one"):
        TilingConfig(tile_size_m=10.0, target_points_per_tile=100)
    with pytest.raises(ValueError, match="halo_m"):
        TilingConfig(tile_size_m=10.0, halo_m=-1.0)
    with pytest.raises(ValueError, match="positive"):
        TilingConfig(tile_size_m=0.0)
