"""What machine a bench ran on: the CPU's vector and matrix extensions (every speed claim names them)."""

from __future__ import annotations

from pathlib import Path

WANTED_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")


def cpu_flags() -> str:
    """The ``WANTED_FLAGS`` this CPU has, space-separated ("unknown" without /proc/cpuinfo)."""
    flags = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags.update(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    return " ".join(f for f in WANTED_FLAGS if f in flags) or "unknown"
