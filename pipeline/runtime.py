"""Process-wide settings for the stage work: how glibc's malloc treats freed memory.

Set once per process, by ``d2hc depth`` and by every Dask worker (``pipeline.runner.cluster``);
they change how fast work runs, never what it computes.
"""

from __future__ import annotations

import ctypes
import ctypes.util

# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def tune_malloc(trim_bytes: int = 1 << 30, mmap_bytes: int = 256 << 20) -> bool:
    """Keep freed memory in this process instead of handing it back to the OS (glibc only);
    True when applied.

    By default glibc maps every block over 32 MB (and Dask's nanny, starting workers with
    MALLOC_TRIM_THRESHOLD_=65536, freezes that at 128 KiB) and returns it when freed, and trims
    the heap's free top. Every large temporary tensor then comes as fresh pages that page-fault
    in, one fault per 4 KB, before any arithmetic: measured here, the plane sweep at 256x192
    ran 2x slower alone and 6x slower with two workers, and the network's four-view gather at
    384x288 took 24 ms instead of 7 ms (13,800 faults a depth step). With blocks up to
    ``mmap_bytes`` (the sweep's largest maps at 768x576 are ~110 MB) taken from the heap and up
    to ``trim_bytes`` of free heap kept, steps reuse the same warm pages. The stage tasks hold
    no data between calls, so returning memory to the system at once buys nothing.
    """
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(_M_TRIM_THRESHOLD, trim_bytes)
                    and libc.mallopt(_M_MMAP_THRESHOLD, mmap_bytes))
    except (OSError, AttributeError):
        return False
