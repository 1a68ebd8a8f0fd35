"""The two file primitives (common/fileio.py): an atomic write that leaves nothing behind
on failure, and a bounded read that refuses what is not a regular file without waiting."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import pytest

from dsarsa.common import fileio
from dsarsa.common.errors import ConfigError
from dsarsa.common.fileio import atomic_file, atomic_write, read_bounded


def test_an_atomic_write_replaces_the_file_whole_with_its_mode_and_bytes(tmp_path):
    path = tmp_path / "f.csv"
    path.write_text("old\n")
    atomic_write(path, "a,b\r\n1,2\r\n", 0o600)
    assert path.read_bytes() == b"a,b\r\n1,2\r\n"  # no newline translation
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    atomic_write(path, b"\x89PNG\x00")
    assert path.read_bytes() == b"\x89PNG\x00" and oct(path.stat().st_mode & 0o777) == "0o644"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.csv"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary_file(tmp_path):
    path = tmp_path / "summary.json"
    path.write_text("whole")
    with pytest.raises(OSError, match="No space left"):
        with atomic_file(path) as f:
            f.write("half")
            raise OSError(28, "No space left on device")
    assert path.read_text() == "whole"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_a_durable_write_syncs_the_file_and_its_folder(tmp_path, monkeypatch):
    synced = []
    real = os.fsync

    def record(fd):
        synced.append(os.path.isdir(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(fileio.os, "fsync", record)
    atomic_write(tmp_path / "j.dsj", b"x", durable=True)
    assert synced == [False, True]
    synced.clear()
    atomic_write(tmp_path / "j.dsj", b"y")
    assert synced == []


@pytest.mark.timeout(10)
@pytest.mark.parametrize(
    "case, fragment",
    [
        ("fifo", "not a regular file"),
        ("device", "not a regular file"),
        ("folder", "is a folder, not a regular file"),
        ("missing", "cannot read (No such file or directory)"),
        ("large", "larger than 8 bytes"),
        ("nul", "cannot read (embedded null byte)"),
    ],
)
def test_a_bounded_read_refuses_what_is_not_a_small_regular_file_in_one_message(tmp_path, case, fragment):
    path = {
        "fifo": tmp_path / "fifo",
        "device": Path("/dev/zero"),
        "folder": tmp_path,
        "missing": tmp_path / "nope",
        "large": tmp_path / "large",
        "nul": "a\x00b",
    }[case]
    if case == "fifo":
        os.mkfifo(path)  # no writer: an open that blocked would hang
    if case == "large":
        path.write_bytes(b"x" * 9)
    with pytest.raises(ConfigError) as info:
        read_bounded(path, 8, "--thing")
    assert str(info.value) == f"--thing {str(path)!r}: {fragment}"


def test_a_bounded_read_reads_up_to_its_limit(tmp_path):
    path = tmp_path / "small"
    path.write_bytes(b"x" * 8)
    assert read_bounded(path, 8, "--thing") == b"x" * 8


@pytest.fixture
def sink(monkeypatch):
    monkeypatch.setattr(fileio.LogSink, "failed", None)
    return fileio.LogSink


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (Linux)")
def test_a_log_on_a_full_disk_keeps_the_reason_and_never_raises(sink, capfd):
    import logging

    full = open("/dev/full", "w")  # every write: ENOSPC
    log = logging.getLogger("test-fileio-full")
    log.propagate = False
    handler = sink(full)
    log.addHandler(handler)
    try:
        log.warning("a line a full disk refuses")
        log.warning("and another")
    finally:
        log.removeHandler(handler)
        with contextlib.suppress(OSError):  # its buffer is flushed, and refused, once more
            full.close()
    assert sink.failed == "No space left on device"
    assert "Traceback" not in capfd.readouterr().err  # none attempted on the failing file


def test_a_stale_temporary_file_never_blocks_a_write(tmp_path):
    """A temporary file left by a process killed mid-write (its name as atomic_file makes
    them) is neither reused nor in the way; the next write succeeds beside it."""
    path = tmp_path / "a.json"
    stale = tmp_path / ".a.json.x1y2z3.tmp"
    stale.write_text("")
    atomic_write(path, "{}")
    assert path.read_text() == "{}" and stale.exists()


def test_a_command_that_did_its_work_but_not_its_log_exits_with_exit_log(sink, monkeypatch, tmp_path):
    from dsarsa.common.errors import EXIT_LOG
    from dsarsa.deploy import cli, figures

    argv = ["figures", "--out", str(tmp_path)]
    monkeypatch.setattr(figures, "main", lambda args: 0)
    assert cli.main(argv) == 0
    monkeypatch.setattr(sink, "failed", "No space left on device")
    assert cli.main(argv) == EXIT_LOG
    monkeypatch.setattr(figures, "main", lambda args: 1)
    assert cli.main(argv) == 1  # a failure of its own is its answer
