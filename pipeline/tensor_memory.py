"""Peak live tensor memory of a block of torch code, on CPU (exact) or CUDA (allocator stats).

On CPU a ``TorchDispatchMode`` sees every tensor an aten op returns; each storage is counted
from its first appearance until the last tensor using it is freed. Scratch memory inside a
single kernel is not seen, so the numbers are what a GPU allocator would report as allocated.
Views and in-place results share an input's storage and count nothing. Used by the start-up
estimate of a view's cost (``pipeline.view_cost``) and the memory benchmarks (``bench/``).
"""

from __future__ import annotations

import weakref
from contextlib import contextmanager

import torch
from torch.utils._python_dispatch import TorchDispatchMode


class _LiveBytes(TorchDispatchMode):
    @classmethod
    def _should_skip_dynamo(cls) -> bool:
        # Nothing compiled runs under this mode; skipping dynamo would wrap __torch_dispatch__ in
        # torch._disable_dynamo, whose first call imports torch._dynamo (2-4 s on a 2-core CPU).
        return False

    def __init__(self):
        super().__init__()
        self.live = 0
        self.peak = 0
        self._refs: dict[int, int] = {}     # storage data_ptr -> number of live tensors using it
        self._sizes: dict[int, int] = {}

    def _release(self, key: int) -> None:
        self._refs[key] -= 1
        if self._refs[key] == 0:
            self.live -= self._sizes.pop(key)
            del self._refs[key]

    def _track(self, t: torch.Tensor) -> None:
        if t.device.type != "cpu" or t.is_sparse:
            return
        storage = t.untyped_storage()
        key, nbytes = storage.data_ptr(), storage.nbytes()
        if key == 0 or nbytes == 0:
            return
        if key not in self._refs:
            self._refs[key] = 0
            self._sizes[key] = nbytes
            self.live += nbytes
            self.peak = max(self.peak, self.live)
        self._refs[key] += 1
        weakref.finalize(t, self._release, key)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        # Views and in-place results alias an input: they allocate nothing (and the input may
        # predate the tracker, so counting it here would charge memory allocated elsewhere).
        inputs = {t.untyped_storage().data_ptr()
                  for t in torch.utils._pytree.tree_leaves((args, kwargs)) if isinstance(t, torch.Tensor)}
        for t in torch.utils._pytree.tree_leaves(out):
            if not isinstance(t, torch.Tensor):
                continue
            key = t.untyped_storage().data_ptr()
            if key in self._refs or key not in inputs:   # tracked storages count their aliases
                self._track(t)
        return out


@contextmanager
def peak_memory(device: torch.device):
    """``with peak_memory(dev) as m: ...`` then ``m["peak_bytes"]`` holds tensors allocated inside."""
    result = {"peak_bytes": 0}
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        yield result
        torch.cuda.synchronize(device)
        result["peak_bytes"] = torch.cuda.max_memory_allocated(device) - base
    else:
        mode = _LiveBytes()
        with mode:
            yield result
        result["peak_bytes"] = mode.peak
