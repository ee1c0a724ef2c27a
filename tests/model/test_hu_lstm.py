"""HU-LSTM's inference step (in place, in row bands) computes what the training step does."""

import pytest
import torch

import model.hu_lstm as hu_lstm
from model.hu_lstm import ConvLSTMCell, band_rows


def _steps(cell, inputs, grad: bool):
    state = None
    with torch.set_grad_enabled(grad):
        for x in inputs:
            state = cell(x, state)
            if grad:
                state = tuple(s.detach() for s in state)
    return state


@pytest.mark.parametrize("min_band_pixels, height", [(1, 13), (1, 16), (1, 3), (1 << 14, 13)])
def test_banded_inference_equals_training_arithmetic(monkeypatch, min_band_pixels, height):
    """Bands of 2 rows (an eighth of 13 or 16, the last one shorter), of 1 row, and one band for
    the whole image: h and c after three steps equal the unbanded training path's."""
    monkeypatch.setattr(hu_lstm, "MIN_BAND_PIXELS", min_band_pixels)
    torch.manual_seed(0)
    cell = ConvLSTMCell(5, 4)
    inputs = [torch.randn(2, 5, height, 7) for _ in range(3)]
    h_ref, c_ref = _steps(cell, inputs, grad=True)
    h, c = _steps(cell, inputs, grad=False)
    assert torch.allclose(h, h_ref, atol=1e-6) and torch.allclose(c, c_ref, atol=1e-6)
    # the skip concatenation given as pieces is the same input
    h_pieces, c_pieces = _steps(cell, [(x[:, :2], x[:, 2:]) for x in inputs], grad=False)
    assert torch.allclose(h_pieces, h_ref, atol=1e-6) and torch.allclose(c_pieces, c_ref, atol=1e-6)


def test_inference_updates_the_state_in_place():
    torch.manual_seed(0)
    cell = ConvLSTMCell(3, 2)
    with torch.inference_mode():
        state = cell(torch.randn(1, 3, 8, 8), None)
        again = cell(torch.randn(1, 3, 8, 8), state)
    assert again[0] is state[0] and again[1] is state[1]


def test_band_rows_are_an_eighth_of_the_image_but_not_too_small():
    assert band_rows(576, 768) == 72            # 576 / 8; 72 x 768 pixels exceed the minimum
    assert band_rows(256, 320) == 52            # ceil(16384 / 320) rows: the minimum band
    assert band_rows(16, 20) == 16              # tiny images: one band
