"""Seconds per training step: the eager training forward against the compiled one (same step).

Run: ``.venv/bin/python bench/train_speed.py [--steps 3] [--depths 128] [--crop 112x80]
[--batch 2] [--views 3] [--threads 2] [--work /tmp/d2hc_train_speed]``

The shipped recipe's step (``configs/train_aerial.yaml``: batch 2, 112x80 crops of 3 views,
bf16 autocast on this CPU, Adam, cross-entropy over the hypotheses) on samples drawn from one
synthetic survey, with ``SweepEngine(net, precision, compile)`` as ``d2hc train`` builds it:
``compile=False`` (the training path before the fast step) and ``compile=True``
(``d2hc train --set compile=true``), each on its own copy of the same initial weights and the
same batches, alternately. Prints the first compiled step (compiling) and the best of the
others.
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import numpy as np
import torch

from model.config import ModelConfig, RegularizerConfig
from model.hypotheses import DepthSampling
from model.inference import SweepEngine
from model.loss import depth_classification_loss
from model.network import DHRMVSNet
from pipeline.scene.readers import read_scene
from pipeline.runtime import tune_malloc
from pipeline.synth import synthesize_scene
from pipeline.training.loop import _to_tensors
from pipeline.training.samples import SampleSpec, SceneSamples, collate

SEED = 4444


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--depths", type=int, default=128)
    parser.add_argument("--crop", default="112x80")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--precision", default="bf16")
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_train_speed"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    tune_malloc()
    crop = tuple(int(v) for v in args.crop.lower().split("x"))
    folder = args.work / "survey"
    if not (folder / "synth_meta.json").is_file():
        synthesize_scene(folder, 12, size=(384, 288), seed=SEED)
    samples = SceneSamples(read_scene(folder), SampleSpec(crop_size=crop, num_views=args.views))
    rng = np.random.default_rng(0)
    batches = [_to_tensors(collate([samples.draw(rng) for _ in range(args.batch)]),
                           torch.device("cpu")) for _ in range(args.steps + 1)]
    sampling = DepthSampling(args.depths, "inverse_depth")
    torch.manual_seed(0)
    first = DHRMVSNet(ModelConfig(regularizer=RegularizerConfig(cost_skip=True)))
    runs = {}
    for name, compile in (("eager", False), ("compiled", True)):
        net = copy.deepcopy(first).train()
        runs[name] = (SweepEngine(net, args.precision, compile),
                      torch.optim.Adam(net.parameters(), lr=1e-4), [])

    def step(name: str, batch: dict) -> float:
        engine, optimizer, _ = runs[name]
        start = time.perf_counter()
        hyp = sampling.hypotheses(batch["depth_min"], batch["depth_max"]).float()
        logits = engine.logits(batch["images"], batch["K"], batch["cam_from_world"], hyp)
        loss, _ = depth_classification_loss(logits, batch["gt_depth"], batch["depth_min"],
                                            batch["depth_max"], sampling)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return time.perf_counter() - start

    print(f"batch {args.batch}, {crop[0]}x{crop[1]} crops of {args.views} views, D={args.depths}, "
          f"{args.precision}, torch threads {torch.get_num_threads()}")
    compile_s = step("compiled", batches[0])
    step("eager", batches[0])
    for batch in batches[1:]:
        for name in runs:
            runs[name][2].append(step(name, batch))
    eager, compiled = min(runs["eager"][2]), min(runs["compiled"][2])
    print(f"first compiled step (compiling): {compile_s:.1f} s")
    print("| training step | s/step |\n| --- | --- |")
    print(f"| eager (before) | {eager:.2f} |\n| compiled | {compiled:.2f} |")
    print(f"speed-up {eager / compiled:.2f}x")


if __name__ == "__main__":
    main()
