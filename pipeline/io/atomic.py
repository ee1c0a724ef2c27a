"""Writing a file so that readers see the old file or the whole new one, never a torn one.

``atomic_write(path)`` yields a binary file object on a temporary file in the same folder with
a unique name (so that two attempts of a retried task never share one), fsyncs it and renames
it over ``path``; on any error (a full disk, say) the temporary file is removed and ``path`` is
untouched. Every writer of run outputs, markers and checkpoints goes through it.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


def temporary_name(path: Path) -> Path:
    """A hidden, unique sibling of ``path`` for staging its new contents."""
    return path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """Write ``path`` atomically: ``with atomic_write(p) as f: f.write(...)``."""
    path = Path(path)
    tmp = temporary_name(path)
    try:
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_write(path) as f:
        f.write(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_arrays_atomic(path: str | os.PathLike, array=None, **arrays) -> None:
    """Write one array as ``.npy`` (``array``) or several named ones as ``.npz`` (``arrays``),
    atomically. Serialised in memory first: ``np.save`` to a file hides a full disk in a short
    write."""
    import io

    import numpy as np

    if (array is None) == (not arrays):
        raise TypeError("write_arrays_atomic: give one array or named arrays, not both")
    buffer = io.BytesIO()
    if array is not None:
        np.save(buffer, array)
    else:
        np.savez(buffer, **arrays)
    write_bytes_atomic(path, buffer.getvalue())
