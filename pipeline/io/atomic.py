"""Writing files and folders so that readers see the old one or the whole new one, never a torn one.

Every file or folder a run or a command leaves behind is written through this module:

- ``atomic_write(path)``: a binary file object, for our own serialisers (PFM, LAS, PLY, JSON);
- ``write_bytes_atomic`` / ``write_text_atomic`` / ``write_arrays_atomic``: whole contents;
- ``atomic_path(path)``: a temporary path, for libraries that open the file themselves
  (rasterio, ``cv2.imwrite``, Open3D, ``shutil.copyfile``); it keeps the suffix of ``path``,
  from which they pick the format (``np.save`` would even append ``.npy`` to a name without it);
- ``atomic_folder(path)``: a folder built beside ``path``, then renamed into place;
- ``remove_folder(path)``: a folder deleted all at once.

How: new contents go to a hidden sibling with a unique name (``.dsm.tif.tmp-<hex>``,
``.dsm.tmp-<hex>.tif``, ``.store.zarr.partial-<hex>``): in the same folder, so on the same
filesystem and the final rename is atomic; unique, so two attempts of a retried task never share
one. Files are fsynced before the rename. On any error (a full disk, a failing encoder) the
temporary is removed and ``path`` is untouched. A killed process can leave a hidden temporary
behind, never a truncated file under the final name.

Folders: a non-empty folder cannot be swapped in one rename, so replacing one takes two (the old
folder to a hidden ``.name.trash-<hex>``, the new one into place), then the old one is deleted.
Between the two renames ``path`` is briefly absent, never a mixture of old and new. Replacing
assumes one writer of ``path`` at a time; creating (``replace=False``) does not.
"""

from __future__ import annotations

import contextlib
import errno
import glob
import io
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


def _sibling(path: Path, kind: str) -> Path:
    return path.with_name(f".{path.name}.{kind}-{uuid.uuid4().hex}")


def temporary_name(path: str | os.PathLike, keep_suffix: bool = False) -> Path:
    """A hidden, unique sibling of ``path`` for staging its new contents: ``.name.ext.tmp-<hex>``,
    or ``.name.tmp-<hex>.ext`` with ``keep_suffix``."""
    path = Path(path)
    if keep_suffix and path.suffix:
        return path.with_name(f".{path.stem}.tmp-{uuid.uuid4().hex}{path.suffix}")
    return _sibling(path, "tmp")


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, keep_suffix: bool = True,
                side_files: bool = False) -> Iterator[Path]:
    """Yield a temporary path to write ``path`` at: ``with atomic_path(p) as tmp:
    cv2.imwrite(str(tmp), image)``.

    When the block ends without an error, the file at the temporary path is fsynced and renamed
    over ``path`` (FileNotFoundError naming ``path`` when the block made none). On an error it is
    removed and ``path`` is untouched; a library call that reports failure by its return value
    must raise inside the block. ``keep_suffix``: the temporary ends in the suffix of ``path``.
    ``side_files``: also remove files named like the temporary plus an ending, which GDAL may
    put beside a raster (``.aux.xml``, ``.ovr``); it lists the folder, so only ask where needed.
    """
    path = Path(path)
    tmp = temporary_name(path, keep_suffix)
    try:
        yield tmp
        if not tmp.is_file():
            raise FileNotFoundError(f"{path}: the writer made no file at {tmp.name}")
        _fsync(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
        if side_files:
            with os.scandir(tmp.parent) as entries:  # tmp's name holds a fresh uuid: only ours
                leftovers = [Path(e.path) for e in entries if e.name.startswith(tmp.name)]
            for leftover in leftovers:
                leftover.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """Write ``path`` atomically: ``with atomic_write(p) as f: f.write(...)``."""
    with atomic_path(path, keep_suffix=False) as tmp, open(tmp, "wb") as f:
        yield f


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_write(path) as f:
        f.write(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_arrays_atomic(path: str | os.PathLike, array=None, **arrays) -> None:
    """Write one array as ``.npy`` (``array``) or several named ones as ``.npz`` (``arrays``),
    atomically. Serialised in memory first: ``np.save`` to a file hides a full disk in a short
    write."""
    write_bytes_atomic(path, arrays_bytes(array, **arrays))


def arrays_bytes(array=None, **arrays) -> bytes:
    """One array as ``.npy`` contents (``array``), or several named ones as ``.npz``."""
    import numpy as np

    if (array is None) == (not arrays):
        raise TypeError("write_arrays_atomic: give one array or named arrays, not both")
    buffer = io.BytesIO()
    if array is not None:
        np.save(buffer, array)
    else:
        np.savez(buffer, **arrays)
    return buffer.getvalue()


def _fsync_files(folder: Path) -> None:
    for root, _, names in os.walk(folder):
        for name in names:
            _fsync(Path(root, name))


def _delete(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike, replace: bool = True) -> Iterator[Path]:
    """Yield an empty folder beside ``path`` (``.name.partial-<hex>``; the parent of ``path``
    must exist) to build ``path`` in; when the block ends without an error, its files are
    fsynced and it is renamed to ``path``.

    ``replace``: an old ``path`` (folder or file) is replaced as the module docstring says;
    else an existing non-empty ``path`` is FileExistsError and the new folder is dropped (someone
    else made ``path`` first). On any error the partial folder is deleted and ``path`` is as it
    was.
    """
    path = Path(path)
    partial = _sibling(path, "partial")
    partial.mkdir()
    try:
        yield partial
        _fsync_files(partial)
        trash = None
        if replace and os.path.lexists(path):
            trash = _sibling(path, "trash")
            os.rename(path, trash)
        try:
            os.rename(partial, path)
        except OSError as exc:
            if trash is not None:
                os.rename(trash, path)
            if exc.errno in (errno.EEXIST, errno.ENOTEMPTY):
                raise FileExistsError(errno.EEXIST, "already exists", str(path)) from exc
            raise
        if trash is not None:
            _delete(trash)
    finally:
        shutil.rmtree(partial, ignore_errors=True)


def remove_folder(path: str | os.PathLike) -> None:
    """Delete the folder ``path`` all at once: rename it to a hidden ``.name.trash-<hex>``, then
    delete that. Nothing to do when there is no ``path``."""
    path = Path(path)
    trash = _sibling(path, "trash")
    try:
        os.rename(path, trash)
    except FileNotFoundError:
        return
    shutil.rmtree(trash)


def remove_leftovers(path: str | os.PathLike) -> None:
    """Delete the partial and trash folders that killed ``atomic_folder(path)`` or
    ``remove_folder(path)`` calls left beside ``path``. Only where no other process may be
    writing ``path`` now."""
    path = Path(path)
    for kind in ("partial", "trash"):
        for stale in path.parent.glob(f".{glob.escape(path.name)}.{kind}-*"):
            shutil.rmtree(stale, ignore_errors=True)
