"""A task as the Dask scheduler sees it: one light function (``run_packed``) and the pickled
bytes of the real call. The scheduler unpickles every graph it is sent; with the stage
function and the run's context in the graph it imported the stages, torch and the model (2 s
before a run's first task, and 190 MiB of its memory). Packed, only the workers unpickle them.
This module imports nothing of the project's."""

from __future__ import annotations

import pickle
from collections.abc import Callable


def packed(func: Callable, args: tuple) -> bytes:
    """``func`` and its positional ``args``, pickled (cloudpickle: also a lambda or a local
    function, as Dask would send them)."""
    import cloudpickle

    return cloudpickle.dumps((func, tuple(args)), protocol=pickle.HIGHEST_PROTOCOL)


def run_packed(payload: bytes, *after):
    """Call the packed function with its arguments, then ``after`` (the dependencies'
    results, which Dask fills in)."""
    func, args = pickle.loads(payload)
    return func(*args, *after)
