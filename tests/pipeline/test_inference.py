"""Which estimator a run uses when the shipped weights are (not) there."""

import pytest

import pipeline.inference as inference
from pipeline.config import ModelSection


def test_network_without_shipped_weights_falls_back_to_plane_sweep(tmp_path, monkeypatch):
    monkeypatch.setattr(inference, "DEFAULT_WEIGHTS", tmp_path / "absent.pt")
    assert inference.resolve_estimator(ModelSection()).estimator == "planesweep"


def test_shipped_weights_select_the_network(tmp_path, monkeypatch):
    weights = tmp_path / "d2hc_aerial.pt"
    weights.write_bytes(b"x")
    monkeypatch.setattr(inference, "DEFAULT_WEIGHTS", weights)
    assert inference.resolve_estimator(ModelSection()).estimator == "network"


def test_an_explicit_missing_checkpoint_is_an_error_not_a_fallback(tmp_path):
    config = inference.resolve_estimator(ModelSection(checkpoint=str(tmp_path / "nope.pt")))
    assert config.estimator == "network"
    with pytest.raises(FileNotFoundError, match="model.checkpoint"):
        inference.checkpoint_path(config)
