"""Depth inference speed: the fast path against today's reference, alternately, in one run.

Run: ``.venv/bin/python bench/speed.py [--compare passes|precision] [--sizes 384x288 768x576]
[--depths 128] [--sources 4] [--threads 2] [--repeats 2] [--precision auto] [--device cpu|cuda]
[--checkpoint FILE] [--seeds 4242 ...] [--no-demo | --demo-only] [--work /tmp/d2hc_speed]``

``--compare passes`` (the default): today's default (one sweep at the input size, D=128, the
fast path) against the coarse-to-fine sweep (D=128 and D=auto for the coarse sweep) and the
run's current default, as ``d2hc run``'s inferencer runs each: first view (compiling included),
best warm view, the speed-up over today's, and depth within 0.25% / 1% of the ground truth of
the central view of each ``--seeds`` survey. The rest of this docstring is ``--compare
precision``.

For each size, a synthetic survey (``d2hc synth``, seed 4242) is rendered and one central view
with its ``--sources`` best neighbours is read through the product's reader, then:
- **reference**: ``SweepEngine(net, "fp32", compile=False)``: float32, NCHW, unfused, one
  warp per source view (the implementation before the fast path);
- **fast**: ``SweepEngine(net, precision, compile=True)``: what ``d2hc run`` runs by default;
each estimates the view ``--repeats`` times, alternately (both see the same machine load); the
best time of each is reported per view and per depth step, with the speed-up. The fast path's
compile time is printed separately (once per process and size; inductor caches it on disk).
Agreement: share of pixels whose depths differ by at most one hypothesis step (the local
spacing of the sampling), and the mean absolute difference of the probabilities.
Convolutions: their FLOPs per step (counted on the reference), the time the fast path spends in
them (profiler) and so its GFLOP/s, next to a lone 3x3 conv of HU-LSTM's first cell (48 -> 64
channels) at the same size, dtype and layout, timed in the same run: the hardware's rate.
``make demo``'s infer stage: the demo's survey run through ``run_pipeline`` on a LocalCluster
with the reference settings (``model.precision=fp32 model.compile=false``) and the defaults;
the summed task seconds of the infer stage of each.
Both paths run in a process with ``pipeline.runtime.tune_malloc`` (as ``d2hc run``), which also
speeds up the reference.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import shutil
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from model.hypotheses import DepthSampling
from model.inference import SweepEngine
from pipeline.checkpoints import DEFAULT_WEIGHTS, load_model
from pipeline.inference import view_batch
from pipeline.runtime import tune_malloc
from pipeline.scene.readers import read_scene
from pipeline.synth import synthesize_scene
from planesweep import timed

SEED = 4242
CONV_OPS = {"cpu": "aten::mkldnn_convolution", "cuda": "aten::convolution"}


def survey_scene(work: Path, width: int, height: int, sources: int, seed: int = SEED):
    """A 3x3-ish synthetic survey at this size and its central view (the one with the most
    sources)."""
    folder = work / f"survey_{width}x{height}" if seed == SEED else work / f"survey_{width}x{height}_{seed}"
    if not (folder / "synth_meta.json").is_file():
        synthesize_scene(folder, 9, size=(width, height), seed=seed)
    scene = read_scene(folder)
    return scene, max(range(len(scene)), key=lambda i: len(scene.neighbor_indices(i, sources)))


def survey_view(work: Path, width: int, height: int, sources: int, device: torch.device):
    """The central view of a 3x3-ish synthetic survey at this size and its best sources."""
    scene, index = survey_scene(work, width, height, sources)
    return view_batch(scene, index, sources, device)


PASSES = {
    "today": ["model.passes=single", "model.depth.num_depths=128"],
    "coarse_to_fine D=128": ["model.passes=coarse_to_fine", "model.depth.num_depths=128"],
    "coarse_to_fine D=auto": ["model.passes=coarse_to_fine", "model.depth.num_depths=auto"],
    "coarse_to_fine D=64": ["model.passes=coarse_to_fine", "model.depth.num_depths=64"],
    "default": [],
    # the same sweeps in compiled float32, where ``auto`` means bf16 (CPUs with AMX or AVX-512-bf16)
    "today fp32": ["model.passes=single", "model.depth.num_depths=128", "model.precision=fp32"],
    "coarse_to_fine D=128 fp32": ["model.passes=coarse_to_fine", "model.depth.num_depths=128",
                                  "model.precision=fp32"],
}
# (a setting that sweeps as an earlier one does, e.g. the default as one of the others at this
# size, is named and not run again)
"""``--compare passes``: today's default (one sweep at the input size, D=128, the fast path)
against the coarse-to-fine sweep and the run's current default, each as ``d2hc run``'s
inferencer runs it (``pipeline.inference.DepthInferencer``)."""


def bench_passes(args, width: int, height: int, device: torch.device) -> list[dict]:
    """Per setting of ``PASSES``: first view (compiling included), best warm view of
    ``--repeats`` taken alternately, and depth against the ground truth, over ``--seeds``."""
    import numpy as np

    from fusion.metrics import depth_metrics
    from pipeline.config import load_run_config
    from pipeline.image_io import read_depth_gt
    from pipeline.inference import DepthInferencer, coarse_levels, scene_view_sampling

    views = [survey_scene(args.work, width, height, args.sources, seed) for seed in args.seeds]
    common = [f"model.num_source_views={args.sources}", f"model.device={device.type}",
              f"model.precision={args.precision}", f"model.torch_threads={args.threads}"]
    inferencers, rows, configs = {}, {}, {}
    for name, settings in PASSES.items():
        if args.settings and name not in args.settings:
            continue
        config = load_run_config(None, common + settings).model
        levels = coarse_levels(config, width, height)
        config = dataclasses.replace(config, passes="coarse_to_fine" if levels else "single")
        same = next((other for other, seen in configs.items() if seen == config), None)
        if same is not None:
            print(f"{width}x{height}: setting {name!r} is {same!r}", flush=True)
            continue
        configs[name] = config
        inferencers[name] = DepthInferencer(config)
        scene, index = views[0]
        first = timed(lambda: inferencers[name].infer(scene, index), device)
        rows[name] = {"setting": name, "size": f"{width}x{height}", "first_s": first, "warm": [],
                      "D": scene_view_sampling(scene, index, config).num_depths, "metrics": []}
    for _ in range(args.repeats):
        for name, inferencer in inferencers.items():
            scene, index = views[0]
            rows[name]["warm"].append(timed(
                lambda: rows[name].update(last=inferencer.infer(scene, index)[0]), device))
    for name, inferencer in inferencers.items():
        preds, gts = [], []
        for k, (scene, index) in enumerate(views):
            depth = rows[name].pop("last") if k == 0 else inferencer.infer(scene, index)[0]
            preds.append(depth.ravel())
            gts.append(read_depth_gt(scene.views[index]).ravel())
        found = depth_metrics(np.concatenate(preds), np.concatenate(gts))
        rows[name].update({k: float(v) for k, v in found.items() if k.startswith("within")})
    return list(rows.values())


def print_passes(rows: list[dict]) -> None:
    print("\n| size | setting | D (coarse) | first view s | warm s/view | speed-up vs today | "
          "first / warm | within 0.25% | within 1% |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    today = {r["size"]: min(r["warm"]) for r in rows if r["setting"] == "today"}
    for r in rows:
        warm = min(r["warm"])
        ratio = f"**{today[r['size']] / warm:.2f}x**" if r["size"] in today else "(not run)"
        print(f"| {r['size']} | {r['setting']} | {r['D']} | {r['first_s']:.1f} | {warm:.1f} | "
              f"{ratio} | {r['first_s'] / warm:.2f} | "
              f"{r['within_0.25pct']:.4f} | {r['within_1pct']:.4f} |")


def conv_flops_per_step(engine: SweepEngine, batch, hyp) -> int:
    """FLOPs of the convolutions of one depth step (counted on an eager step)."""
    with torch.inference_mode():
        context = engine.net.prepare(batch.images, batch.K, batch.cam_from_world)
        states = engine.net.initial_states(context)
        with FlopCounterMode(display=False) as counter:
            engine.net.step(context, hyp[:, 0], states)
    return sum(v for op, v in counter.get_flop_counts()["Global"].items()
               if "convolution" in str(op))


def conv_seconds_per_step(engine: SweepEngine, batch, hyp, device: torch.device, steps: int = 4
                          ) -> float:
    """Seconds per depth step the fast path spends in convolution kernels (profiler)."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with torch.inference_mode():
        context = engine.prepare(batch.images, batch.K, batch.cam_from_world)
        states = engine.net.initial_states(context)
        engine.step(context, hyp[:, 0], states)
        with profile(activities=activities) as prof:
            for i in range(steps):
                _, states = engine.step(context, hyp[:, i], states)
    total = 0.0
    for event in prof.key_averages():
        if event.key == CONV_OPS[device.type]:
            total += (event.device_time_total if device.type == "cuda" else event.self_cpu_time_total)
    return total * 1e-6 / steps


def lone_conv_gflops(width: int, height: int, dtype: torch.dtype, device: torch.device) -> float:
    """GFLOP/s of HU-LSTM cell 0's 3x3 conv (48 -> 64) alone, channels-last, in ``dtype``."""
    x = torch.randn(1, 48, height, width, device=device).to(dtype).contiguous(
        memory_format=torch.channels_last)
    w = torch.randn(64, 48, 3, 3, device=device).to(dtype).contiguous(memory_format=torch.channels_last)
    b = torch.randn(64, device=device).to(dtype)
    with torch.inference_mode():
        for _ in range(3):
            F.conv2d(x, w, b, padding=1)
        best = min(timed(lambda: F.conv2d(x, w, b, padding=1), device) for _ in range(10))
    return 2 * 48 * 64 * 9 * width * height / best / 1e9


def agreement(fast, ref, hyp) -> tuple[float, float]:
    """(share of pixels within one local depth step of the reference, mean |prob difference|)."""
    steps = torch.diff(hyp[0].double())
    index = torch.searchsorted(hyp[0].double(), ref.depth[0].double()).clamp(1, steps.numel())
    local_step = steps[index - 1]
    within = ((fast.depth[0].double() - ref.depth[0].double()).abs() <= local_step).double().mean()
    return float(within), float((fast.prob - ref.prob).abs().mean())


def bench_size(args, width: int, height: int, device: torch.device, checkpoint: Path) -> dict:
    batch = survey_view(args.work, width, height, args.sources, device)
    hyp = DepthSampling(args.depths, "inverse_depth").hypotheses(batch.depth_min, batch.depth_max).float()
    reference = SweepEngine(load_model(checkpoint, device)[0], "fp32", compile=False)
    fast = SweepEngine(load_model(checkpoint, device)[0], args.precision, compile=True)

    def run(engine):
        return engine.estimate(batch.images, batch.K, batch.cam_from_world, hyp, 1, "parabola")

    compile_s = timed(lambda: fast.estimate(batch.images, batch.K, batch.cam_from_world,
                                            hyp[:, :2], 1, "parabola"), device)
    seconds = {"reference": [], "fast": []}
    results = {}
    for _ in range(args.repeats):
        for name, engine in (("reference", reference), ("fast", fast)):
            seconds[name].append(timed(lambda: results.update({name: run(engine)}), device))
    within, prob_diff = agreement(results["fast"], results["reference"], hyp)
    flops = conv_flops_per_step(reference, batch, hyp)
    fast_conv_s = conv_seconds_per_step(fast, batch, hyp, device)
    peak = lone_conv_gflops(width, height, fast.dtype, device)
    peak_mem = None
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        run(fast)
        peak_mem = torch.cuda.max_memory_allocated(device) / 2**30
    return {"size": f"{width}x{height}", "ref_s": min(seconds["reference"]),
            "fast_s": min(seconds["fast"]), "compile_s": compile_s, "within_step": within,
            "prob_diff": prob_diff, "conv_gflop": flops / 1e9, "fast_conv_s": fast_conv_s,
            "peak_gflops": peak, "dtype": str(fast.dtype).removeprefix("torch."),
            "compiled": fast.compiled, "peak_gpu_gb": peak_mem}


def demo_infer_seconds(work: Path, precision: str) -> tuple[float, float]:
    """Infer-stage task seconds of ``make demo``'s run, reference settings then defaults."""
    from pipeline.config import load_run_config
    from pipeline.demo import _scene, demo_overrides
    from pipeline.runner import run_pipeline

    scene, _ = _scene(work / "demo_scene", 30, (256, 192), 7)
    out = []
    for settings in (["model.precision=fp32", "model.compile=false"],
                     [f"model.precision={precision}"]):
        run_dir = work / "demo_run"
        shutil.rmtree(run_dir, ignore_errors=True)
        config = load_run_config(None, demo_overrides(48, None) + settings)
        summary = run_pipeline(scene, run_dir, config)
        out.append(next(s.task_s for s in summary.stages if s.stage == "infer"))
    return out[0], out[1]


def print_tables(rows: list[dict], D: int, device: torch.device) -> None:
    print("\n| size | reference s/view | fast s/view | speed-up | ms/step ref / fast | "
          "depth within 1 step | mean |prob diff| |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['size']} | {r['ref_s']:.2f} | {r['fast_s']:.2f} | **{r['ref_s'] / r['fast_s']:.2f}x** | "
              f"{r['ref_s'] / D * 1e3:.0f} / {r['fast_s'] / D * 1e3:.0f} | {r['within_step']:.4f} | "
              f"{r['prob_diff']:.4f} |")
    print(f"\n| size | conv GFLOP/step | fast path: conv ms/step | conv GFLOP/s | lone 3x3 conv "
          f"GFLOP/s ({rows[0]['dtype']}, channels-last) | share of that rate |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        achieved = r["conv_gflop"] / r["fast_conv_s"]
        print(f"| {r['size']} | {r['conv_gflop']:.2f} | {r['fast_conv_s'] * 1e3:.1f} | {achieved:.0f} | "
              f"{r['peak_gflops']:.0f} | {achieved / r['peak_gflops']:.2f} |")
    if device.type == "cuda":
        print("\n| size | fast s/view | peak GPU memory GB |")
        print("| --- | --- | --- |")
        for r in rows:
            print(f"| {r['size']} | {r['fast_s']:.2f} | {r['peak_gpu_gb']:.2f} |")
    print(f"\ngoal: >= 4x per view at every size (8x the aim): "
          f"{'met' if all(r['ref_s'] / r['fast_s'] >= 4 for r in rows) else 'NOT met'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["384x288", "768x576"])
    parser.add_argument("--depths", type=int, default=128)
    parser.add_argument("--sources", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2, help="torch threads (CPU)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--precision", default="auto", help="the fast path's model.precision")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--no-demo", action="store_true", help="skip the demo's infer stage")
    parser.add_argument("--demo-only", action="store_true", help="only the demo's infer stage")
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_speed"))
    parser.add_argument("--compare", choices=("passes", "precision"), default="passes",
                        help="passes: today's default against coarse-to-fine (PASSES); "
                             "precision: the fp32 eager reference against the fast path")
    parser.add_argument("--settings", nargs="+", choices=tuple(PASSES), default=None,
                        help="--compare passes: run only these rows of PASSES (default: all)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[SEED],
                        help="--compare passes: surveys whose central view's depth is scored")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    device = torch.device(args.device)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    tune_malloc()
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    name = f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""
    from machine import cpu_flags

    print(f"device {device}{name}, cpu flags {cpu_flags()}, torch threads "
          f"{torch.get_num_threads()}, D={args.depths}, {args.sources} source views, "
          f"{args.checkpoint.name}, best of {args.repeats} alternate runs")
    if args.compare == "passes":
        rows = []
        for size in args.sizes:
            width, height = (int(v) for v in size.lower().split("x"))
            rows += bench_passes(args, width, height, device)
            print_passes(rows)
        return
    rows = []
    for size in ([] if args.demo_only else args.sizes):
        width, height = (int(v) for v in size.lower().split("x"))
        rows.append(bench_size(args, width, height, device, args.checkpoint))
        r = rows[-1]
        print(f"{r['size']}: reference {r['ref_s']:.2f} s, fast {r['fast_s']:.2f} s "
              f"({r['dtype']}, compiled {r['compiled']}, compile {r['compile_s']:.1f} s)", flush=True)
    if rows:
        print_tables(rows, args.depths, device)
    if not args.no_demo and device.type == "cpu":
        before, after = demo_infer_seconds(args.work, args.precision)
        print(f"\nmake demo, infer stage task seconds: reference settings {before:.1f} s, "
              f"defaults {after:.1f} s ({before / after:.2f}x)")


if __name__ == "__main__":
    main()
