"""What a crash can have cost a run folder: the window before a run's last done marker in which
files it renamed into place may not have reached the disk (``cluster.verify_recent_s: auto``).

- A killed process (SIGKILL, the OOM killer, a lost worker) loses nothing it wrote: the
  kernel's page cache holds the file until it writes it back. Only a crash of the kernel or
  the power loses it, and the host then boots again: so where this host has not booted since
  the run's last marker, the window is 0 and nothing needs reading back.
- Where it has, Linux writes a dirty page back once it is ``vm.dirty_expire_centisecs`` old, at
  the flusher's next wake-up (``vm.dirty_writeback_centisecs``): files renamed within their sum
  (plus the journal's commit interval, ``JOURNAL_MARGIN_S``) before the crash may be lost. The
  defaults make that 35 s; some hosts set the expiry to 10 min.
- Object storage keeps what it acknowledged (0 s); a network file system's writers are other
  hosts, whose kernels this one cannot see (``FALLBACK_S``).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("d2hc.verify")

FALLBACK_S = 120.0
"""The window where this host cannot tell (a network file system, /proc unreadable)."""
JOURNAL_MARGIN_S = 30.0
"""Added to the kernel's writeback delay: ext4's and xfs's journal commit interval (5 s by
default, longer on some mounts) and the time a crash takes."""
NETWORK_FILE_SYSTEMS = ("nfs", "nfs4", "cifs", "smb3", "smbfs", "lustre", "gpfs", "beegfs",
                        "ceph", "glusterfs", "9p", "afs", "panfs", "pvfs2", "orangefs", "wekafs")
"""File systems whose files other hosts write (``fuse.*`` counts too: sshfs, s3fs, ...)."""


@dataclass(frozen=True)
class Window:
    """Seconds before the last marker whose views are read back, and why, for the log."""

    seconds: float
    reason: str


def boot_time(proc: Path = Path("/proc")) -> float | None:
    """When this host booted (Unix seconds; ``btime`` of /proc/stat), None where unreadable."""
    try:
        for line in (proc / "stat").read_text().splitlines():
            if line.startswith("btime "):
                return float(line.split()[1])
    except (OSError, ValueError):
        pass
    return None


def kernel_writeback_s(proc: Path = Path("/proc")) -> float | None:
    """The longest a renamed file's data waits in the page cache before the kernel writes it
    back (``dirty_expire_centisecs`` + ``dirty_writeback_centisecs``, seconds); None where
    unreadable."""
    try:
        expire, interval = (int((proc / "sys/vm" / name).read_text())
                            for name in ("dirty_expire_centisecs", "dirty_writeback_centisecs"))
    except (OSError, ValueError):
        return None
    return (expire + interval) / 100.0


def file_system_type(path: str | os.PathLike, proc: Path = Path("/proc")) -> str | None:
    """The type of the file system holding ``path`` (the longest mount point above it in
    ``/proc/mounts``), None where unreadable."""
    target = os.path.realpath(path)
    best, kind = "", None
    try:
        lines = (proc / "mounts").read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        fields = line.split()
        if len(fields) < 3:
            continue
        mount = fields[1].replace("\\040", " ")
        inside = target == mount or target.startswith(mount.rstrip("/") + "/")
        if inside and len(mount) >= len(best):
            best, kind = mount, fields[2]
    return kind


def lost_write_window(location, last_marker_unix: float | None,
                      proc: Path = Path("/proc")) -> Window:
    """The ``Window`` of a run folder (a ``RunLocation``) whose newest done marker was written
    at ``last_marker_unix`` (None: no marker has a time)."""
    if not location.is_local:
        return Window(0.0, "object storage keeps what it acknowledged")
    kind = file_system_type(location.local_path(), proc)
    if kind is None or kind in NETWORK_FILE_SYSTEMS or kind.startswith("fuse"):
        return Window(FALLBACK_S, f"{kind or 'an unknown'} file system: its writers' kernels "
                                  "are not this host's")
    booted = boot_time(proc)
    if booted is not None and last_marker_unix is not None and booted < last_marker_unix:
        return Window(0.0, "this host has not restarted since the last marker: its page cache "
                           "lost nothing")
    delay = kernel_writeback_s(proc)
    if delay is None:
        return Window(FALLBACK_S, "the kernel's writeback settings are unreadable")
    return Window(delay + JOURNAL_MARGIN_S,
                  f"this host restarted after the last marker; the kernel writes dirty pages "
                  f"back within {delay:g} s")
