"""The run folder's disk: checks before a run, and one-line messages for what goes wrong there.

``check_run_folder`` refuses an ``OUT`` that is a file or on a read-only file system before
anything is written; ``disk_error_message`` turns the OSError of a full or read-only disk, met
at any point of a run, into ``OUT ... on <mount> (<device>): no space left (the run needs about
N GB more, M GB free)``. Nothing here writes into ``OUT``.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
from pathlib import Path

# Bytes a run writes per pixel of a view, about: the store's maps (depth, prob, filtered
# depth, mask, c_geo, num_consistent: ~18 B, zstd saves little on them), a tile PLY point
# (x, y, z doubles, RGB, c_geo, num_consistent: 35 B) where a pixel survives the filter, and its
# copy in the merged cloud.
_BYTES_PER_PIXEL = 18 + 2 * 35
DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)


class RunFolderError(ValueError):
    """The run folder cannot be used or written (a file, read-only, a full disk): one line."""


def is_disk_error(exc: BaseException) -> bool:
    """True for the OSError of a full disk, an exceeded quota or a read-only file system."""
    return isinstance(exc, OSError) and exc.errno in DISK_ERRNOS


def run_bytes_estimate(num_views: int, height: int, width: int) -> int:
    """About how many bytes a whole run of ``num_views`` views of height x width writes."""
    return num_views * height * width * _BYTES_PER_PIXEL


def existing_parent(path: Path) -> Path:
    """``path`` or its nearest parent that exists."""
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def mount_of(path: str | os.PathLike) -> tuple[Path, str]:
    """(mount point, device) of the file system holding ``path`` (or its nearest existing
    parent); the device from /proc/mounts, or "?" where that is not readable."""
    path = existing_parent(Path(path))
    dev = path.stat().st_dev
    while path != path.parent and path.parent.stat().st_dev == dev:
        path = path.parent
    device = "?"
    try:
        for line in Path("/proc/mounts").read_text().splitlines():
            fields = line.split()
            if len(fields) >= 3 and fields[1] == str(path):
                device = f"{fields[0]}, {fields[2]}"
    except OSError:
        pass
    return path, device


def _gb(n: float) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 5e7 else f"{n / 1e6:.1f} MB"


_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


def refuse_url(path: str | os.PathLike, what: str = "OUT") -> None:
    """``RunFolderError`` when ``path`` is written as a URL (``s3://bucket/run``, ``file:///x``):
    run folders are local paths, and a URL read as one would become the local folder
    ``./s3:/bucket/run``."""
    text = os.fspath(path)
    match = _URL.match(text)
    if match:
        scheme = match.group(0)[:-3]
        hint = (f"give the path itself ({text[len(match.group(0)):] or '/'})" if
                scheme.lower() == "file" else "run folders must be local paths (or a shared "
                "file system mounted on every worker); object storage is not supported yet")
        raise RunFolderError(f"{what} {text}: a {scheme}:// URL, not a folder; {hint}")


def check_run_folder(out: str | os.PathLike) -> None:
    """``RunFolderError`` (one line) unless ``out`` can be a run folder: a local path (not a URL),
    an existing folder or a path that can be created, on a writable file system. Creates
    nothing."""
    refuse_url(out)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"OUT {out} is a file; expected a run folder (a new path, or the "
                             "folder of an earlier d2hc run to continue)")
    parent = existing_parent(out)
    if not parent.is_dir():
        raise RunFolderError(f"OUT {out}: {parent} is a file, so the run folder cannot be "
                             "created there; expected a folder path")
    if os.statvfs(parent).f_flag & os.ST_RDONLY:
        mount, device = mount_of(parent)
        raise RunFolderError(f"OUT {out} on {mount} ({device}): read-only file system; expected "
                             "a writable folder")


def warn_if_short_of_space(out: str | os.PathLike, run_bytes: int, log) -> None:
    """Log a warning when the free space under ``out`` is below what the run still needs: its
    ``run_bytes`` less what ``out`` holds already (counted only when the disk has less free
    than the whole run: a walk of a resumed run folder's files, 80,000 at 10,000 views)."""
    free = shutil.disk_usage(existing_parent(Path(out))).free
    if free >= run_bytes:
        return
    needed_bytes = run_bytes - folder_bytes(Path(out))
    if free < needed_bytes:
        mount, device = mount_of(out)
        log.warning("OUT %s on %s (%s): %s free, the run writes about %s; it stops when the disk "
                    "is full (free space, then run again to continue)", out, mount, device,
                    _gb(free), _gb(needed_bytes))


def folder_bytes(path: Path) -> int:
    """Bytes of the files under ``path`` (0 when it does not exist)."""
    if not path.exists():
        return 0
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def disk_error_message(exc: OSError, out: str | os.PathLike, needed_bytes: int | None) -> str:
    """The one line for an OSError of the disk under ``out`` (``DISK_ERRNOS``)."""
    out = Path(out)
    mount, device = mount_of(out)
    where = f"OUT {out} on {mount} ({device})"
    if exc.errno == errno.EROFS:
        return f"{where}: read-only file system; expected a writable folder"
    free = shutil.disk_usage(mount).free
    more = ""
    if needed_bytes is not None:
        more = f"the run needs about {_gb(max(needed_bytes - folder_bytes(out), 0))} more, "
    return (f"{where}: no space left ({more}{_gb(free)} free); free space, then run the same "
            "command again to continue")
