"""Shared helpers (import them: `from tests.conftest import ...`): the two modes of the
slave's kernel, and the waits of the tests that start processes.

The waits give up when nothing has progressed for STALL seconds (a run's journal, logs,
results and output have not grown, a process has used no CPU), not after a fixed budget,
so a slow or loaded machine only makes them slower. The check that no process is left
behind gives exiting processes GRACE seconds first, and counts a zombie as gone.
"""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import pytest

T = TypeVar("T")

STALL = 60.0
"""Seconds without progress after which a wait gives up. A run shows progress every second
or so on a quiet machine; its longest silence (a start: imports, TLS, the router) is a few
seconds, so this allows a machine 10x slower and more."""
CAP = 1200.0
"""Seconds after which a wait gives up even while progress goes on (a livelock that logs)."""
HANG_CAP = 1800
"""pytest-timeout of the tests built on these waits: they fail on a stall long before; this
only catches a hang outside them (in-process reference runs take seconds)."""
GRACE = 20.0
"""Seconds processes get to exit (on their parent-death signal, or a SIGTERM sent to them)
before they are called left behind."""
PROGRESS_EVERY = 0.5
"""Seconds between two looks at progress (it stats files) while a wait polls its predicate."""


def wait_for(
    predicate: Callable[[], T],
    progress: Callable[[], object],
    *,
    stall: float = STALL,
    cap: float = CAP,
    poll: float = 0.02,
    what: str = "the condition",
    dump: Callable[[], str] = str,
) -> T:
    """Poll `predicate` until it returns a true value, which is returned. AssertionError
    (naming `what`, then `dump()`) when `progress()` has returned the same value for `stall`
    seconds, or after `cap` seconds in all."""
    every = min(PROGRESS_EVERY, stall / 4)
    start = last = looked = time.monotonic()
    seen = progress()
    while not (got := predicate()):
        now = time.monotonic()
        if now - looked >= every:
            looked, mark = now, progress()
            if mark != seen:
                seen, last = mark, now
        if now - last > stall:
            raise AssertionError(f"no progress for {stall:g} s while waiting for {what}\n{dump()}")
        if now - start > cap:
            raise AssertionError(f"still waiting for {what} after {cap:g} s, though progressing\n{dump()}")
        time.sleep(poll)
    return got


def running(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie (an exited child not reaped yet:
    the init of a container may reap a killed parent's orphans only seconds later)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def cpu_seconds(pid: int) -> float:
    """CPU time of process `pid` and its reaped children (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return 0.0
    return sum(int(f) for f in fields[11:15]) / os.sysconf("SC_CLK_TCK")


def tree_bytes(*paths: Path) -> int:
    """Bytes of the files at `paths`, folders walked (a run folder: journal, logs, pids)."""
    total = 0
    for path in paths:
        try:
            if path.is_dir():
                total += sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
            elif path.exists():
                total += path.stat().st_size
        except FileNotFoundError:  # a file replaced meanwhile (pids.json, results)
            pass
    return total


def left_behind(pids: dict[str, int], grace: float = GRACE) -> dict[str, int]:
    """Those of `pids` (name: pid) still running after up to `grace` seconds of waiting
    for them to exit; {} as soon as none is."""
    deadline = time.monotonic() + grace
    while (left := {n: p for n, p in pids.items() if running(p)}) and time.monotonic() < deadline:
        time.sleep(0.05)
    return left


def describe(left: dict[str, int]) -> str:
    return ", ".join(f"{n} (pid {p})" for n, p in left.items())


class Outbox:
    """A role's outbox for tests without a bus: records each put as (key, payload), or as
    (key, decoded Message) when given the run id to decode with."""

    def __init__(self, run_id: str | None = None):
        self.run_id = run_id
        self.sent: list[tuple[str, Any]] = []

    def put(self, key: str, payload: bytes) -> None:
        from dsarsa.common.wire import decode

        self.sent.append((key, payload if self.run_id is None else decode(payload, self.run_id)))

    def close(self) -> None:
        pass


class NoLink:
    """A receiver whose link settings do nothing (a role's service built without a bus)."""

    def set_link(self, *args) -> None:
        pass


class Output:
    """The lines of a text pipe, read by a thread, so that a wait never blocks on it."""

    def __init__(self, stream):
        self.lines: list[str] = []
        self.chars = 0
        self.done = False
        self.thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self.thread.start()

    def _read(self, stream) -> None:
        try:
            for line in stream:
                self.lines.append(line)
                self.chars += len(line)
        finally:
            self.done = True

    def text(self) -> str:
        return "".join(self.lines)


def run(argv: list[str], *, watch: Iterable[Path] = (), stall: float = STALL, **popen) -> subprocess.CompletedProcess:
    """subprocess.run(argv, capture_output=True, text=True) that gives up when the process
    has made no progress (output, CPU time, the bytes of `watch`) for `stall` seconds."""
    watch = tuple(watch)
    proc = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True, **popen
    )
    out, err = Output(proc.stdout), Output(proc.stderr)
    try:
        wait_for(
            lambda: proc.poll() is not None and out.done and err.done,
            lambda: (out.chars, err.chars, cpu_seconds(proc.pid), tree_bytes(*watch)),
            stall=stall,
            what=f"{argv[:4]} to end",
            dump=lambda: f"stdout:\n{out.text()[-3000:]}\nstderr:\n{err.text()[-3000:]}",
        )
    finally:
        if proc.poll() is None:
            stop(proc)
    return subprocess.CompletedProcess(argv, proc.returncode, out.text(), err.text())


def stop(proc: subprocess.Popen, grace: float = GRACE) -> None:
    """SIGTERM the process group of `proc` (its own session), SIGKILL it after `grace` s."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(grace)
    except ProcessLookupError:
        pass
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


NUMBA = importlib.util.find_spec("numba") is not None
"""Whether numba is importable here: without it a bank asked to run compiled runs its
kernel interpreted (and says so), so a comparison of the two modes would compare one
mode with itself."""
MODES = [
    pytest.param(True, id="compiled", marks=pytest.mark.skipif(not NUMBA, reason="numba is not importable")),
    pytest.param(False, id="interpreted"),
]
"""The `compiled=` of DSarsaBank, as parameters: the kernel compiled by numba on numpy
arrays, then interpreted on Python lists."""
