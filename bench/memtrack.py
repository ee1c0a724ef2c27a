"""Peak live tensor memory of a block of torch code: ``pipeline.tensor_memory`` (its home since
the start-up estimate of ``d2hc run`` uses it), importable here as before by the benchmarks."""

from pipeline.tensor_memory import peak_memory

__all__ = ["peak_memory"]
