"""Benchmark ``model.planesweep.plane_sweep_depth`` against the network's streaming inference.

One reference view and 4 sources (V = 5) of random texture on a synthetic rig. For each image
size and D, prints the plane sweep's time per view and, since both estimators stream over
depth, the time per depth step of each, measured in the same run and on the same device. Per
step times are differences between a D-step and a short run, so the one-off costs (the
network's features, the warper set-up) do not count. The network is ``DHRMVSNet(ModelConfig())``
(untrained weights: the time does not depend on them) run by ``model.inference.estimate_depth``.

Usage: python bench/planesweep.py [--device cpu] [--threads N] [--network-steps 6]
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from model.config import ModelConfig
from model.hypotheses import DepthSampling
from model.inference import estimate_depth
from model.network import DHRMVSNet
from model.planesweep import PlaneSweepConfig, plane_sweep_depth

SIZES = ((192, 144), (384, 288))
DEPTHS = (64, 128)
NUM_VIEWS = 5
SHORT_RUN_STEPS = 2


def synthetic_views(width: int, height: int, device: torch.device):
    """images (1, V, 3, H, W), K (1, V, 3, 3), cam_from_world (1, V, 4, 4): sources on a circle."""
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, NUM_VIEWS, 3, height, width, generator=g)
    f = 0.8 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64).repeat(1, NUM_VIEWS, 1, 1)
    for v in range(1, NUM_VIEWS):
        a = 2 * math.pi * v / (NUM_VIEWS - 1)
        T[0, v, :2, 3] = torch.tensor([math.cos(a), math.sin(a)], dtype=torch.float64) * 0.3
    return images.to(device), K.expand(1, NUM_VIEWS, 3, 3).to(device), T.to(device)


def timed(fn, device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start


def hypotheses(num_depths: int, device: torch.device) -> torch.Tensor:
    sampling = DepthSampling(num_depths=num_depths, spacing="inverse_depth")
    return sampling.hypotheses(torch.tensor([2.0], dtype=torch.float64),
                               torch.tensor([20.0], dtype=torch.float64)).to(device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--network-steps", type=int, default=6,
                        help="depth steps of the network run that gives its per-step time")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    net = DHRMVSNet(ModelConfig()).eval().to(device)
    config = PlaneSweepConfig()
    print(f"device {device}, {torch.get_num_threads()} threads, V = {NUM_VIEWS}, {config}")
    print(f"{'size':>9} {'D':>4} {'sweep s/view':>13} {'sweep ms/step':>14} "
          f"{'net ms/step':>12} {'step ratio sweep/net':>21}")
    for width, height in SIZES:
        images, K, T = synthetic_views(width, height, device)
        short = hypotheses(SHORT_RUN_STEPS, device)
        plane_sweep_depth(images, K, T, short, config)                          # warm-up
        sweep_short = timed(lambda: plane_sweep_depth(images, K, T, short, config), device)
        net_long = hypotheses(SHORT_RUN_STEPS + args.network_steps, device)
        estimate_depth(net, images, K, T, short)                                # warm-up
        net_short_s = timed(lambda: estimate_depth(net, images, K, T, short), device)
        net_long_s = timed(lambda: estimate_depth(net, images, K, T, net_long), device)
        net_step = (net_long_s - net_short_s) / args.network_steps
        for num_depths in DEPTHS:
            hyp = hypotheses(num_depths, device)
            total = timed(lambda: plane_sweep_depth(images, K, T, hyp, config), device)
            step = (total - sweep_short) / (num_depths - SHORT_RUN_STEPS)
            print(f"{width:>4}x{height:<4} {num_depths:>4} {total:>13.3f} {step * 1e3:>14.2f} "
                  f"{net_step * 1e3:>12.1f} {step / net_step:>21.3f}")


if __name__ == "__main__":
    main()
