"""pycolmap, imported so that SIGTERM still ends the process.

Importing pycolmap installs glog's failure-signal handler, SIGTERM included. On SIGTERM that
handler prints a stack trace and then, measured here, hangs instead of exiting: ``kill PID`` of
a ``d2hc train`` run (or of any process that read a COLMAP model) left it alive, holding its
memory, until SIGKILL. The SIGTERM disposition from before the import is put back; glog keeps
reporting real crashes (SIGSEGV, SIGABRT, ...). glog's INFO messages are silenced. Import
pycolmap through this module.
"""

from __future__ import annotations

import ctypes
import signal
import threading

_before = signal.getsignal(signal.SIGTERM)

import pycolmap  # noqa: E402  (after recording the disposition it overrides)


def _restore_sigterm(before) -> None:
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, before if before is not None else signal.SIG_DFL)
    elif before in (signal.SIG_DFL, None):
        # signal.signal only works in the main thread; the C library's works in any
        ctypes.CDLL(None).signal(int(signal.SIGTERM), ctypes.c_void_p(0))  # 0 = SIG_DFL


_restore_sigterm(_before)
# glog's INFO lines (the undistorter prints one per image) would land in the middle of d2hc's
# own output; warnings and errors still show.
pycolmap.logging.minloglevel = int(pycolmap.logging.Level.WARNING)

__all__ = ["pycolmap"]
