"""Which floating-point type the network's convolutions run in, per device.

``auto`` picks bf16 where the hardware runs it much faster than float32 (CPUs with AMX or
AVX-512-bf16; CUDA GPUs with native bf16, i.e. compute capability 8.0 and up), fp16 on older
CUDA GPUs with tensor cores (7.x), and float32 elsewhere. Reduced precision applies to the
convolutions only (autocast); each module keeps in float32 what its accuracy needs (see the
``Precision:`` paragraphs of ``model.cost``, ``model.hu_lstm``, ``model.layers``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import torch

Precision = Literal["auto", "fp32", "bf16", "fp16"]
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def cpu_supports_bf16() -> bool:
    """True on CPUs with AMX or AVX-512-bf16 (where bf16 convolutions are ~5x faster than fp32)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " amx_bf16" in flags or " avx512_bf16" in flags


def resolve_precision(precision: str, device: torch.device) -> torch.dtype:
    """The dtype ``precision`` (one of ``PRECISIONS``) means on ``device``; fp16 needs CUDA."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        if device.type == "cuda":
            major, _ = torch.cuda.get_device_capability(device)
            return torch.bfloat16 if major >= 8 else torch.float16 if major == 7 else torch.float32
        return torch.bfloat16 if device.type == "cpu" and cpu_supports_bf16() else torch.float32
    if precision == "fp16" and device.type != "cuda":
        raise ValueError(f"precision fp16 runs on CUDA only (device {device}); use bf16 or fp32")
    return _DTYPES[precision]
