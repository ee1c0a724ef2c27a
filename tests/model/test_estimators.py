"""Every estimator family behind the one interface ``d2hc run``'s inferencer calls."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from model.estimators import ESTIMATORS
from model.hypotheses import DepthSampling
from model.narrow import NarrowSampling, inverse_depth_step
from model.planesweep import PlaneSweepConfig
from pipeline.checkpoints import DEFAULT_NARROW_WEIGHTS, DEFAULT_WEIGHTS, load_model


def _views(B=1, V=3, H=32, W=48):
    g = torch.Generator().manual_seed(0)
    images = torch.rand(B, V, 3, H, W, generator=g)
    K = torch.tensor([[40.0, 0, W / 2 - 0.5], [0, 40.0, H / 2 - 0.5], [0, 0, 1]]).expand(B, V, 3, 3)
    T = torch.eye(4).expand(B, V, 4, 4).clone()
    T[:, 1, 0, 3], T[:, 2, 1, 3] = 0.3, -0.3
    planes = DepthSampling(6, "inverse_depth").hypotheses(torch.full((B,), 4.0),
                                                          torch.full((B,), 9.0)).float()
    return images, K.clone(), T, planes


@pytest.mark.parametrize("name, levels", [("network", 0), ("network", 1), ("planesweep", 0),
                                          ("planesweep", 1)])
def test_each_estimator_gives_a_depth_in_range_and_a_probability_per_pixel(name, levels):
    config = SimpleNamespace(precision="fp32", compile=False, coarse_to_fine=NarrowSampling(),
                             planesweep=PlaneSweepConfig())
    loaded = []

    def load_weights(which):
        loaded.append(which)
        return load_model(DEFAULT_WEIGHTS if which == "network" else DEFAULT_NARROW_WEIGHTS)[0]

    estimator = ESTIMATORS[name].build(config, load_weights).for_levels(levels)
    images, K, T, planes = _views()
    estimator.warm_up(images, K, T, planes[:, [0, 2, 5]], 1, "parabola")
    est = estimator.estimate(images, K, T, planes, 1, "parabola")
    assert est.depth.shape == est.prob.shape == (1, 32, 48)
    assert est.depth.dtype == est.prob.dtype == torch.float32
    assert not estimator.compiled
    # within the planes' range, or (two passes) the narrow window past its ends: 1.75 steps
    inverse, step = est.depth.reciprocal(), float(inverse_depth_step(planes)[0])
    assert (inverse >= 1 / planes.max() - 1.75 * step - 1e-6).all()
    assert (inverse <= 1 / planes.min() + 1.75 * step + 1e-6).all()
    assert ((est.prob >= 0) & (est.prob <= 1)).all()
    # the network's weights are loaded when it is built; the narrow pass's only for two passes
    expected = {"network": ["network"] + (["narrow"] if levels else []), "planesweep": []}[name]
    assert loaded == expected
