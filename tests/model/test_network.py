"""DH-RMVSNet shapes, size errors, gradients, training steps and released-layout loading."""

import pytest
import torch

from configs import preset_path
from configs.loader import load_yaml
from model.config import ModelConfig
from model.hypotheses import DepthSampling
from model.inference import estimate_depth
from model.loss import depth_classification_loss
from model.network import DHRMVSNet
from model.released import ours_to_released_key
from pipeline.checkpoints import load_model, save_checkpoint

PRESETS = ["model_released", "model_paper"]


def _preset(name):
    return load_yaml(ModelConfig, preset_path(name))


def _cameras(B, V, H, W):
    K = torch.tensor([[1.2 * W, 0, (W - 1) / 2], [0, 1.2 * W, (H - 1) / 2], [0, 0, 1]])
    T = torch.eye(4).expand(B, V, 4, 4).clone()
    for v in range(1, V):
        T[:, v, 0, 3] = 0.1 * v
    return K.expand(B, V, 3, 3).clone(), T


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("size", [(16, 16), (24, 40), (36, 48)])
def test_output_shapes(preset, size):
    H, W = size
    net = DHRMVSNet(_preset(preset)).eval()
    K, T = _cameras(1, 3, H, W)
    hyp = DepthSampling(4, "depth").hypotheses(torch.tensor([1.0]), torch.tensor([4.0]))
    images = torch.rand(1, 3, 3, H, W)
    with torch.no_grad():
        assert net(images, K, T, hyp).shape == (1, 4, H, W)
    est = estimate_depth(net, images, K, T, hyp)
    assert est.depth.shape == est.prob.shape == (1, H, W)


def test_non_square_full_size_image_runs():
    net = DHRMVSNet(_preset("model_released")).eval()
    H, W = 576, 768
    K, T = _cameras(1, 2, H, W)
    hyp = DepthSampling(2, "depth").hypotheses(torch.tensor([1.0]), torch.tensor([4.0]))
    est = estimate_depth(net, torch.rand(1, 2, 3, H, W), K, T, hyp)
    assert est.depth.shape == (1, H, W)


@pytest.mark.parametrize("size", [(30, 40), (32, 42)])
def test_sizes_not_multiple_of_four_are_rejected(size):
    H, W = size
    net = DHRMVSNet(_preset("model_released"))
    K, T = _cameras(1, 2, H, W)
    with pytest.raises(ValueError, match="multiples of 4"):
        net(torch.rand(1, 2, 3, H, W), K, T, torch.tensor([[1.0, 2.0]]))


def test_mismatched_camera_shapes_are_rejected():
    net = DHRMVSNet(_preset("model_released"))
    K, T = _cameras(1, 3, 16, 16)
    with pytest.raises(ValueError, match="cam_from_world"):
        net(torch.rand(1, 2, 3, 16, 16), K, T, torch.tensor([[1.0, 2.0]]))


def _training_batch(B=2, V=3, H=16, W=24, D=8):
    K, T = _cameras(B, V, H, W)
    sampling = DepthSampling(D, "inverse_depth")
    dmin, dmax = torch.full((B,), 1.0), torch.full((B,), 5.0)
    gt = torch.rand(B, H, W) * 3.5 + 1.2
    gt[:, :2] = 0  # some invalid pixels
    return torch.rand(B, V, 3, H, W), K, T, sampling, dmin, dmax, gt


@pytest.mark.parametrize("preset", PRESETS)
def test_gradients_reach_every_parameter(preset):
    torch.manual_seed(0)
    net = DHRMVSNet(_preset(preset))
    images, K, T, sampling, dmin, dmax, gt = _training_batch()
    logits = net(images, K, T, sampling.hypotheses(dmin, dmax))
    loss, _ = depth_classification_loss(logits, gt, dmin, dmax, sampling)
    loss.backward()
    dead = [n for n, p in net.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not dead, f"no gradient reaches {dead}"


@pytest.mark.parametrize("preset", PRESETS)
def test_two_training_steps_reduce_loss_on_a_fixed_batch(preset):
    torch.manual_seed(0)
    net = DHRMVSNet(_preset(preset))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    images, K, T, sampling, dmin, dmax, gt = _training_batch()
    hyp = sampling.hypotheses(dmin, dmax)
    losses = []
    for _ in range(3):
        loss, _ = depth_classification_loss(net(images, K, T, hyp), gt, dmin, dmax, sampling)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(torch.isfinite(torch.tensor(losses)))
    assert losses[2] < losses[0]


def test_released_layout_has_the_published_shapes():
    net = DHRMVSNet(_preset("model_released"))
    released = {ours_to_released_key(k): tuple(v.shape) for k, v in net.state_dict().items()}
    assert sum(p.numel() for p in net.parameters()) == 198_706
    expected = {
        "feature.conv0_0.0.weight": (16, 3, 3, 3), "feature.conv0_1.0.weight": (32, 16, 3, 3),
        "feature.conv2_2.0.weight": (32, 32, 3, 3), "feature.conv.weight": (32, 96, 3, 3), "feature.conv.bias": (32,),
        "cost_regularization.cell_list.0.conv.weight": (64, 48, 3, 3),
        "cost_regularization.cell_list.1.conv.weight": (64, 32, 3, 3),
        "cost_regularization.cell_list.2.conv.weight": (64, 32, 3, 3),
        "cost_regularization.cell_list.3.conv.weight": (64, 48, 3, 3),
        "cost_regularization.cell_list.4.conv.weight": (32, 40, 3, 3),
        "cost_regularization.deconv_0.conv.weight": (16, 16, 3, 3),
        "cost_regularization.deconv_1.gn.weight": (16,),
        "cost_regularization.conv_0.weight": (1, 8, 3, 3),
        "gatenet.0.0.weight": (4, 32, 3, 3), "gatenet.0.1.weight": (4,),
        "gatenet.1.stem.0.0.weight": (4, 4, 1, 1), "gatenet.1.stem.1.weight": (4, 4, 1, 1),
        "gatenet.1.stem.2.weight": (4,), "gatenet.2.weight": (1, 4, 1, 1),
    }
    for key, shape in expected.items():
        assert released[key] == shape, key


@pytest.mark.parametrize("prefix", ["", "module."])
def test_released_checkpoint_loads_into_a_working_model(tmp_path, prefix):
    torch.manual_seed(1)
    source = DHRMVSNet(_preset("model_released")).eval()
    state = {prefix + ours_to_released_key(k): v for k, v in source.state_dict().items()}
    path = tmp_path / "released.ckpt"
    torch.save({"model": state, "epoch": 5}, path)
    net, meta = load_model(path)
    assert meta["source"] == "released"
    K, T = _cameras(1, 3, 16, 16)
    images = torch.rand(1, 3, 3, 16, 16)
    hyp = DepthSampling(6, "inverse_depth").hypotheses(torch.tensor([1.0]), torch.tensor([3.0]))
    with torch.no_grad():
        assert torch.allclose(net(images, K, T, hyp), source(images, K, T, hyp))


def test_released_checkpoint_with_foreign_keys_is_rejected(tmp_path):
    path = tmp_path / "other.ckpt"
    torch.save({"model": {"encoder.weight": torch.zeros(1)}}, path)
    with pytest.raises(ValueError, match="encoder.weight"):
        load_model(path)


def test_own_checkpoint_round_trip_keeps_config_and_metadata(tmp_path):
    net = DHRMVSNet(_preset("model_paper"))
    path = tmp_path / "ours.pt"
    save_checkpoint(path, net, metadata={"steps": 7, "preset": "model_paper"})
    loaded, meta = load_model(path)
    assert loaded.config == net.config and meta["steps"] == 7
    for (k, a), (_, b) in zip(net.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
