"""Raster windows: they partition the raster in block-aligned pieces sized from a budget, and a
halo stays inside the raster."""

import numpy as np
import pytest

from tiling.windows import Window, raster_windows, window_side


@pytest.mark.parametrize("shape, side", [((1300, 1100), 512), ((512, 512), 512), ((7, 3000), 1024)])
def test_windows_cover_every_cell_exactly_once_on_block_edges(shape, side):
    hits = np.zeros(shape, np.int32)
    for window in raster_windows(shape, side):
        hits[window.slices()] += 1
        assert window.row % side == 0 and window.col % side == 0
    np.testing.assert_array_equal(hits, 1)


def test_window_side_keeps_the_grown_window_within_the_budget():
    side = window_side(64 * 2 ** 20, 64, halo=65, align=512)
    assert side == 512 and (side + 130) ** 2 * 64 <= 64 * 2 ** 20
    assert window_side(1 * 2 ** 30, 24, align=512) == 6656        # 6656^2 * 24 B < 1 GiB
    assert window_side(1, 64, halo=65) == 512                     # never below one block


def test_a_grown_window_is_clipped_to_the_raster_and_holds_its_core():
    window = Window(0, 512, 512, 88)
    grown = window.grown(65, (1300, 600))
    assert grown == Window(0, 447, 577, 153)
    rows, cols = window.within(grown)
    assert (rows, cols) == (slice(0, 512), slice(65, 153))
    with pytest.raises(ValueError):
        grown.within(window)
