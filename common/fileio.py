"""The project's file primitives: an atomic write, a bounded read of a regular file, and
a role's log, whose failed writes are kept rather than raised.

Every file dsarsa writes (results, journals' headers, credentials, CSVs, figures, reports)
goes through `atomic_file`, so that a reader never sees half a file, a crash or a full
disk never truncates an existing one, and nothing is left behind that blocks the next
write. Every file it reads whose path may come from a user or a message goes through
`read_bounded`, so that a FIFO, a device or a huge file is refused rather than read.
"""

from __future__ import annotations

import logging
import os
import stat
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, ClassVar

from dsarsa.common.errors import ConfigError


def fsync_dir(path: Path) -> None:
    """Make a rename or creation inside `path`'s folder durable."""
    fd = os.open(path.parent if str(path.parent) else ".", os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_file(path: str | Path, mode: int = 0o644, *, text: bool = True, durable: bool = False) -> Iterator[IO]:
    """A new file that replaces `path` only when the `with` block ends without error.

    The data goes to a fresh temporary file beside `path` (mkstemp: created with O_EXCL,
    so no planted file or link is followed), with permissions `mode` from its creation;
    it is renamed over `path` at the end. On any error, ENOSPC included, the temporary
    file is removed and `path` is left as it was. `durable` fsyncs the file and its folder.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(
            fd, "w" if text else "wb", encoding="utf-8" if text else None, newline="" if text else None
        ) as f:
            yield f
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    if durable:
        fsync_dir(path)


def atomic_write(path: str | Path, data: str | bytes, mode: int = 0o644, *, durable: bool = False) -> None:
    """Write `data` (text as UTF-8) to `path` with `atomic_file`."""
    with atomic_file(path, mode, text=isinstance(data, str), durable=durable) as f:
        f.write(data)


class LogSink(logging.StreamHandler):
    """A role's log on stderr (its log file under dsarsa up). A write that fails (a full
    disk, a read-only folder) is kept, the first one's reason in `LogSink.failed`, and no
    traceback is attempted on the same failing file; the role's work goes on, and its exit
    status says so (errors.EXIT_LOG)."""

    failed: ClassVar[str | None] = None

    def handleError(self, record: logging.LogRecord) -> None:
        exc = sys.exc_info()[1]
        if LogSink.failed is None:
            LogSink.failed = str(getattr(exc, "strerror", None) or exc)


RESUME_MARK = "; to resume: "
"""Where a role's last line turns from why it ended to how to resume it: `dsarsa up`, which
gives its own resume command (with the run's folder), keeps what comes before."""


def say(line: str) -> None:
    """A role's own last line on stderr; a failure to write it is kept as LogSink's."""
    try:
        print(line, file=sys.stderr, flush=True)
    except OSError as exc:
        LogSink.failed = LogSink.failed or str(exc.strerror or exc)


def write_probe(folder: str | Path) -> str | None:
    """Why a file cannot be written in `folder` now (the OS's reason), or None if it can:
    a page written, synced and removed."""
    try:
        with tempfile.TemporaryFile(dir=folder) as f:
            f.write(b"\0" * 4096)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        return str(exc.strerror or exc)
    return None


def read_bounded(path: str | Path, limit: int, what: str) -> bytes:
    """At most `limit` bytes of a regular file (never a FIFO, device or folder); any
    failure is one ConfigError naming `what` and the path.

    The file is opened without blocking (a FIFO swapped in after the check is not waited
    on) and checked again, by its descriptor, before anything is read."""
    name = repr(str(path))

    def refuse(st: os.stat_result) -> None:
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"{what} {name}: is a folder, not a regular file")
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{what} {name}: not a regular file")
        if st.st_size > limit:
            raise ConfigError(f"{what} {name}: larger than {limit} bytes")

    try:
        refuse(os.stat(path))
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        try:
            refuse(os.fstat(fd))
            with os.fdopen(fd, "rb", closefd=False) as f:
                data = f.read(limit + 1)
        finally:
            os.close(fd)
    except ConfigError:
        raise
    except (OSError, ValueError) as exc:  # ValueError: a NUL in the path
        detail = getattr(exc, "strerror", None) or exc
        raise ConfigError(f"{what} {name}: cannot read ({detail})") from None
    if len(data) > limit:
        raise ConfigError(f"{what} {name}: larger than {limit} bytes")
    return data
