"""One compilation per machine and image size: worker processes that would compile the same
graphs take turns, so that the first compiles and the others load its work from inductor's
on-disk cache (``TORCHINDUCTOR_CACHE_DIR``, default ``/tmp/torchinductor_$USER``).

The lock is an exclusive ``flock`` on ``d2hc-compile-<key>.lock`` in that folder: held only
while an engine compiles its graphs on a three-plane sweep (``DepthInferencer.warm_up``), never
while a view is inferred. Processes on other machines have caches of their own.
"""

from __future__ import annotations

import fcntl
import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

log = logging.getLogger(__name__)


def inductor_cache_dir() -> Path:
    """The folder inductor caches compiled graphs in on this machine."""
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    return Path(cache_dir())


@contextmanager
def compile_turn(key: str) -> Iterator[float]:
    """Hold this machine's compile lock for ``key`` (e.g. "768x576x5"); yields the seconds
    spent waiting for another process's turn. Without a writable cache folder, no lock."""
    folder = inductor_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        handle = open(folder / f"d2hc-compile-{key}.lock", "a")
    except OSError as exc:
        log.debug("no compile lock in %s (%s)", folder, exc)
        yield 0.0
        return
    with handle:
        start = time.perf_counter()
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield time.perf_counter() - start
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
