"""HU-LSTM's inference step in row bands against one band (the whole image at once).

Run: ``.venv/bin/python bench/lstm_bands.py [--sizes 320x256 768x576] [--depths 16] [--threads 2]``

Streaming depth inference (``model.inference.estimate_depth``, ``model_released``, 3 views) with
the default bands (``model.hu_lstm.band_rows``) and with ``MIN_BAND_PIXELS`` raised so that each
cell computes its gates for the whole image in one go, run alternately; prints seconds per depth
step (best of ``--repeats``), peak live tensor memory (``bench/memtrack.py``) and the ratios, and
checks that both give the same depth and probability maps.
"""

from __future__ import annotations

import argparse
import time

import torch

import model.hu_lstm as hu_lstm
from depth_memory import make_inputs
from memtrack import peak_memory
from model.config import ModelConfig
from model.hypotheses import DepthSampling
from model.inference import estimate_depth
from model.network import DHRMVSNet


def run(net, inputs, hyp, min_band_pixels: int):
    hu_lstm.MIN_BAND_PIXELS = min_band_pixels
    start = time.perf_counter()
    estimate = estimate_depth(net, *inputs, hyp, refinement="parabola")
    return time.perf_counter() - start, estimate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["320x256", "768x576"])
    parser.add_argument("--depths", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: leave default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    net = DHRMVSNet(ModelConfig()).eval()
    default = hu_lstm.MIN_BAND_PIXELS
    variants = {"bands": default, "one band": 1 << 40}
    print(f"torch threads {torch.get_num_threads()}, D={args.depths}, 3 views, model_released")
    print(f"{'size':>9} {'variant':>9} {'rows/band':>9} {'s/step':>7} {'peak MB':>8}")
    summary = []
    for size in args.sizes:
        width, height = (int(v) for v in size.split("x"))
        inputs = make_inputs(3, width, height, torch.device("cpu"))
        hyp = DepthSampling(args.depths, "inverse_depth").hypotheses(torch.tensor([2.0]),
                                                                      torch.tensor([10.0]))
        seconds = {name: [] for name in variants}
        results, peaks = {}, {}
        for name, pixels in variants.items():
            with peak_memory(torch.device("cpu")) as mem:
                _, results[name] = run(net, inputs, hyp, pixels)
            peaks[name] = mem["peak_bytes"] / 2**20
        for _ in range(args.repeats):          # alternately, so both see the same load
            for name, pixels in variants.items():
                seconds[name].append(run(net, inputs, hyp, pixels)[0] / args.depths)
        hu_lstm.MIN_BAND_PIXELS = default
        for name, pixels in variants.items():
            hu_lstm.MIN_BAND_PIXELS = pixels
            rows = hu_lstm.band_rows(height, width)
            print(f"{size:>9} {name:>9} {rows:>9} {min(seconds[name]):>7.3f} {peaks[name]:>8.1f}")
        hu_lstm.MIN_BAND_PIXELS = default
        same = all(torch.equal(getattr(results["bands"], f), getattr(results["one band"], f))
                   for f in ("depth", "prob"))
        summary.append((size, min(seconds["one band"]) / min(seconds["bands"]),
                        peaks["bands"] / peaks["one band"], same))
    print("\nbands vs one band")
    print(f"{'size':>9} {'speed-up':>9} {'peak memory':>12} {'same maps':>10}")
    for size, speed, memory, same in summary:
        print(f"{size:>9} {speed:>8.2f}x {memory:>12.3f} {'yes' if same else 'NO':>10}")


if __name__ == "__main__":
    main()
