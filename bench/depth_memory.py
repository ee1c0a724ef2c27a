"""Peak memory and time per view of streaming depth inference, against full-volume baselines.

Run: ``.venv/bin/python bench/depth_memory.py [--views 3] [--device cpu|cuda] [--fast | --fast-only]``

Measured in one run, printed as a table and as ratios:
- streaming (``model.inference.estimate_depth``) at 160x128 and 320x256 for D = 32..256;
- ratio of peak memory at D=256 to D=32 (target <= 1.1);
- a logits-volume baseline (the training forward under no_grad: all D logits held, then
  softmax, arg-max and max) and a cost-volume baseline (all D cost maps built first, MVSNet
  style, then regularised) at D=256; streaming peak as a share of each (target <= 0.25).
- floors, as shares of the logits-volume baseline: the tensors every depth step needs at once
  (features of all views, the recurrent state of the five cells, the running arg-max), which no
  fp32 implementation of this network goes below; and the peak of feature extraction alone
  (``net.prepare``), which no implementation that runs DRENet on whole images goes below (its
  GroupNorms take statistics over the whole image).
Peak memory counts live tensors (``bench/memtrack.py``: exact on CPU, allocator stats on CUDA).

``--fast`` adds the fast path (``SweepEngine(net, "auto", compile=True)``, what ``d2hc run``
runs): its compiled kernels allocate outside torch's dispatcher, so on a CPU its peak is read
from the kernel instead, per size and D in a fresh process: the resident-set high-water mark
(``VmHWM``, reset through ``/proc/self/clear_refs`` after a warm-up of 4 depths at the same size
compiled everything) above the resident set at the reset, with glibc told to return every
freed block at once. Beside it, the same path holding all D logits (then softmax, arg-max):
the logits-volume baseline in the same precision.
"""

from __future__ import annotations

import argparse
import ctypes
import subprocess
import sys
import time
from pathlib import Path

import torch

from memtrack import peak_memory
from model.config import ModelConfig
from model.hypotheses import DepthSampling
from model.inference import estimate_depth
from model.network import DHRMVSNet
from model.streaming import StreamingArgmax

SIZES = ((160, 128), (320, 256))
DEPTHS = (32, 64, 128, 256)


def make_inputs(views: int, width: int, height: int, device):
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, views, 3, height, width, generator=g)
    K = torch.tensor([[1.2 * width, 0, (width - 1) / 2], [0, 1.2 * width, (height - 1) / 2], [0, 0, 1]])
    T = torch.eye(4).expand(1, views, 4, 4).clone()
    for v in range(1, views):
        T[0, v, 0, 3] = 0.05 * v
    return images.to(device), K.expand(1, views, 3, 3).clone().to(device), T.to(device)


def logits_volume_baseline(net, images, K, T, hyp):
    """All D logits held, then softmax over depth: depth and probability of the winner."""
    with torch.inference_mode():
        prob = torch.softmax(net(images, K, T, hyp), dim=1)
        best, index = prob.max(dim=1)
        return hyp.gather(1, index.flatten(1)).view_as(best), best


def cost_volume_baseline(net, images, K, T, hyp):
    """MVSNet-style: the (D, C, H, W) cost volume first, then the regulariser over it."""
    with torch.inference_mode():
        ctx = net.prepare(images, K, T)
        src, warper = ctx.src_features, ctx.warper
        volume = torch.stack([net.cost(ctx.ref_features, warper.warp_in_chunks(src, hyp[:, i])).neg_()
                              for i in range(hyp.shape[1])], dim=1)
        states, logits = None, []
        for i in range(hyp.shape[1]):
            logit, states = net.regularizer.step(volume[:, i], states)
            logits.append(logit)
        prob = torch.softmax(torch.stack(logits, dim=1), dim=1)
        return prob.max(dim=1)


def held_by_every_step(net, images, K, T, hyp) -> int:
    """Bytes of the features, the recurrent state and the running arg-max after one step."""
    with torch.inference_mode():
        ctx = net.prepare(images, K, T)
        logit, states = net.step(ctx, hyp[:, 0])
        winner = StreamingArgmax()
        winner.update(logit, hyp[:, 0])
        tensors = [ctx.ref_features, ctx.src_features, *(t for s in states for t in s),
                   winner.running_max, winner.sum_exp, winner.best_value, winner.best_index]
        storages = {t.untyped_storage().data_ptr(): t.untyped_storage().nbytes() for t in tensors}
        return sum(storages.values())


def measure(fn, device, repeats=1):
    with peak_memory(device) as mem:
        fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return mem["peak_bytes"] / 2**20, (time.perf_counter() - start) / repeats


def _status_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"/proc/self/status has no {field}")


def fast_child(width: int, height: int, depths: int, mode: str, views: int, threads: int) -> None:
    """In a fresh process: peak resident memory (MB) of one fast-path run above its start."""
    from model.inference import SweepEngine

    libc = ctypes.CDLL("libc.so.6")
    libc.mallopt(-3, 64 << 10)       # M_MMAP_THRESHOLD: large blocks mapped, returned on free
    libc.mallopt(-1, 128 << 10)      # M_TRIM_THRESHOLD
    if threads:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    engine = SweepEngine(DHRMVSNet(ModelConfig()).eval(), "auto", compile=True)
    images, K, T = make_inputs(views, width, height, torch.device("cpu"))

    def run(D):
        hyp = DepthSampling(D, "inverse_depth").hypotheses(torch.tensor([2.0]), torch.tensor([10.0]))
        if mode == "stream":
            return engine.estimate(images, K, T, hyp)
        with torch.inference_mode():
            prob = torch.softmax(engine.logits(images, K, T, hyp), dim=1)
            return prob.max(dim=1)

    run(4)     # compiles every graph (the arg-max's counters turn dynamic at the third step)
    Path("/proc/self/clear_refs").write_text("5")
    start = _status_mb("VmRSS")
    run(depths)
    print(f"{_status_mb('VmHWM') - start:.1f}")


def fast_peak_mb(width: int, height: int, depths: int, mode: str, views: int, threads: int) -> float:
    out = subprocess.run([sys.executable, __file__, "--fast-child", f"{width}x{height}", str(depths),
                          mode, "--views", str(views), "--threads", str(threads)],
                         check=True, capture_output=True, text=True).stdout
    return float(out.strip().splitlines()[-1])


def fast_table(views: int, threads: int) -> None:
    print(f"\nfast path (compiled, {views} views): peak resident memory MB above the start of the run")
    print(f"{'size':>9} {'D':>4} {'stream MB':>10}")
    for width, height in SIZES:
        peaks = {}
        for D in DEPTHS:
            peaks[D] = fast_peak_mb(width, height, D, "stream", views, threads)
            print(f"{width}x{height:<4} {D:>4} {peaks[D]:>10.1f}", flush=True)
        volume = fast_peak_mb(width, height, 256, "logits", views, threads)
        print(f"{width}x{height}: D256/D32 {peaks[256] / peaks[32]:.3f}; against the logits "
              f"volume in the same precision ({volume:.1f} MB at D=256): "
              f"{peaks[256] / volume:.3f}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=3, help="views per sample (reference included)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: leave default)")
    parser.add_argument("--fast", action="store_true", help="also the fast path (CPU: VmHWM)")
    parser.add_argument("--fast-only", action="store_true", help="only the fast path")
    parser.add_argument("--fast-child", nargs=3, metavar=("WxH", "D", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.fast_child:
        size, D, mode = args.fast_child
        width, height = (int(v) for v in size.split("x"))
        return fast_child(width, height, int(D), mode, args.views, args.threads)
    if args.fast_only:
        return fast_table(args.views, args.threads)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    net = DHRMVSNet(ModelConfig()).to(device).eval()
    print(f"device {device}, torch threads {torch.get_num_threads()}, views {args.views}, "
          f"model_released ({sum(p.numel() for p in net.parameters())} parameters)")
    print(f"{'size':>9} {'D':>4} {'stream MB':>10} {'s/view':>8}")
    ratios = []
    for width, height in SIZES:
        images, K, T = make_inputs(args.views, width, height, device)
        peaks = {}
        for D in DEPTHS:
            hyp = DepthSampling(D, "inverse_depth").hypotheses(torch.tensor([2.0], device=device),
                                                               torch.tensor([10.0], device=device))
            peak, seconds = measure(lambda: estimate_depth(net, images, K, T, hyp), device)
            peaks[D] = peak
            print(f"{width}x{height:<4} {D:>4} {peak:>10.1f} {seconds:>8.2f}", flush=True)
        full, _ = measure(lambda: logits_volume_baseline(net, images, K, T, hyp), device)
        cost, _ = measure(lambda: cost_volume_baseline(net, images, K, T, hyp), device)
        features, _ = measure(lambda: torch.inference_mode()(net.prepare)(images, K, T), device)
        held = held_by_every_step(net, images, K, T, hyp) / 2**20
        ratios.append((f"{width}x{height}", peaks[256] / peaks[32], peaks[256] / full, full,
                       peaks[256] / cost, cost, features / full, held / full))
    print("\nratios (streaming peak memory)")
    print(f"{'size':>9} {'D256/D32':>9} {'vs logits-volume':>17} {'(MB)':>8} {'vs cost-volume':>15} "
          f"{'(MB)':>8} {'floor: features':>16} {'held by every step':>19}")
    for size, flat, vs_full, full, vs_cost, cost, features, held in ratios:
        print(f"{size:>9} {flat:>9.3f} {vs_full:>17.3f} {full:>8.1f} {vs_cost:>15.3f} {cost:>8.1f} "
              f"{features:>16.3f} {held:>19.3f}")
    print("targets: D256/D32 <= 1.1; streaming <= 0.25 of the full-volume implementation")
    print("floors (shares of the logits-volume peak): 'held by every step' = features, recurrent "
          "state and running arg-max, under any fp32 implementation of this network; 'features' = "
          "the peak of DRENet on whole images, under any implementation that runs it so")
    if args.fast:
        fast_table(args.views, args.threads)


if __name__ == "__main__":
    main()
