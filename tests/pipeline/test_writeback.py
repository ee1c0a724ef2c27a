"""How much of a run a resume reads back (``cluster.verify_recent_s: auto``): nothing where the
host has not restarted since the run's last marker, the kernel's writeback delay where it has,
a fixed window on a network file system. The host's /proc is replaced by a folder of the same
files, so that each case is exact."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.run_location import run_location
from pipeline.writeback import (FALLBACK_S, JOURNAL_MARGIN_S, file_system_type,
                                lost_write_window)

MARKER_UNIX = 1_800_000_000.0


def _proc(folder: Path, booted: float, expire_cs: int = 3000, interval_cs: int = 500,
          mounts: str = "/dev/sda1 / ext4 rw 0 0\n") -> Path:
    (folder / "sys" / "vm").mkdir(parents=True)
    (folder / "stat").write_text(f"cpu  1 2 3 4\nbtime {int(booted)}\nprocesses 9\n")
    (folder / "sys/vm/dirty_expire_centisecs").write_text(f"{expire_cs}\n")
    (folder / "sys/vm/dirty_writeback_centisecs").write_text(f"{interval_cs}\n")
    (folder / "mounts").write_text(mounts)
    return folder


def test_a_host_that_has_not_restarted_lost_nothing(tmp_path):
    proc = _proc(tmp_path / "proc", booted=MARKER_UNIX - 86400)
    window = lost_write_window(run_location(tmp_path / "run"), MARKER_UNIX, proc)
    assert window.seconds == 0.0 and "not restarted" in window.reason


@pytest.mark.parametrize("expire_cs, expected_s", [(3000, 35.0), (60000, 605.0)])
def test_after_a_restart_the_window_is_the_kernels_writeback_delay(tmp_path, expire_cs,
                                                                   expected_s):
    """Linux's default expiry (30 s) and a host set to 10 min, both with the flusher's 5 s."""
    proc = _proc(tmp_path / "proc", booted=MARKER_UNIX + 300, expire_cs=expire_cs)
    window = lost_write_window(run_location(tmp_path / "run"), MARKER_UNIX, proc)
    assert window.seconds == expected_s + JOURNAL_MARGIN_S
    assert f"{expected_s:g} s" in window.reason


def test_network_file_systems_and_object_storage(tmp_path):
    mounts = ("/dev/sda1 / ext4 rw 0 0\nserver:/export /mnt/shared nfs4 rw 0 0\n"
              "sshfs#me@host: /mnt/remote fuse.sshfs rw 0 0\n")
    proc = _proc(tmp_path / "proc", booted=MARKER_UNIX - 86400, mounts=mounts)
    assert file_system_type("/mnt/shared/runs/a", proc) == "nfs4"
    assert file_system_type("/mnt/sharedx/run", proc) == "ext4"   # a mount point's prefix only
    for folder in ("/mnt/shared/runs/a", "/mnt/remote/run"):
        assert lost_write_window(run_location(folder), MARKER_UNIX, proc).seconds == FALLBACK_S
    assert lost_write_window(run_location("s3://bucket/run"), MARKER_UNIX, proc).seconds == 0.0


def test_an_unreadable_proc_falls_back(tmp_path):
    window = lost_write_window(run_location(tmp_path / "run"), MARKER_UNIX, tmp_path / "none")
    assert window.seconds == FALLBACK_S
