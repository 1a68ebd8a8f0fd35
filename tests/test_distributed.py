"""The distributed service with real processes on Zenoh over loopback (`dsarsa up`).

Each test starts one `dsarsa up` (its own router on a free port), compares with the
in-process runner (`dsarsa run`) where it should be equal, and checks that no process of the run is left.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from dsarsa.common.credentials import Bundle
from dsarsa.common.errors import ConfigError
from dsarsa.common.transport import CONNECT_S
from dsarsa.common.wire import Keys
from dsarsa.deploy.cli import main
from dsarsa.deploy.compose import run_once
from dsarsa.deploy.runargs import ArgumentParser, add_run_arguments, config_from_args
from dsarsa.deploy.up import (
    external_processes,
    free_endpoint,
    master_reason,
    parse_external,
    run_credentials,
    slave_groups,
)
from dsarsa.master.results import results as payload
from dsarsa.master.service import ending
from tests.conftest import GRACE, HANG_CAP, Output, cpu_seconds, describe, left_behind, running, tree_bytes, wait_for

# Every wait in these tests gives up on a stall (tests/conftest.py); the cap is for a hang elsewhere.
pytestmark = [pytest.mark.distributed, pytest.mark.timeout(HANG_CAP)]
ROOT = Path(__file__).resolve().parents[1]
STANDARD = ("seed", "episode_returns", "episode_lengths", "step_rewards", "predicted_delay")


def config(*flags: str):
    p = ArgumentParser()
    add_run_arguments(p)
    return config_from_args(p.parse_args([*flags, "--out", "unused.json"]))


def reference(*flags: str) -> dict:
    """What `dsarsa run` writes for these flags, computed in this process."""
    cfg = config(*flags)
    return payload(cfg, [run_once(cfg, r) for r in range(cfg.runs)])


def standard(data: dict) -> list[dict]:
    return [{k: r[k] for k in STANDARD if k in r} for r in data["runs"]]


class Up:
    """One `dsarsa up` in its own process group; logs dumped on failure. Its waits give up
    when neither its output nor its run folder nor its results file has grown for a stall."""

    UP_STOP = 60.0
    """Seconds `dsarsa up` gets to stop on SIGTERM (it SIGKILLs its roles 2 x 5 s after)."""

    def __init__(self, tmp: Path, *flags: str, env: dict | None = None, preexec=None):
        self.out = tmp / "out.json"
        self.run_dir = tmp / "out.run"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "dsarsa.deploy.cli", "up", *flags, "--out", str(self.out)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
            env=None if env is None else {**os.environ, **env},
            preexec_fn=preexec,
        )
        self.output = Output(self.proc.stdout)
        self.lines = self.output.lines
        self.seen = 0  # lines before this one are behind the last wait_for

    def progress(self) -> tuple[int, int]:
        return self.output.chars, tree_bytes(self.run_dir, self.out)

    def wait_for(self, text: str) -> str:
        """The first line printed after the last one found so far that holds `text`,
        however long the run takes to get there."""

        def found() -> str | None:
            done = self.output.done  # before reading the lines: each is in before it is set
            for i in range(self.seen, len(self.lines)):
                if text in self.lines[i]:
                    self.seen = i + 1
                    return self.lines[i]
            if done:
                raise AssertionError(f"`dsarsa up` ended before printing {text!r}:\n{self.dump()}")
            return None

        return wait_for(found, self.progress, what=f"`dsarsa up` to print {text!r}", dump=self.dump)

    def finish(self) -> tuple[int, dict | None]:
        wait_for(
            lambda: self.proc.poll() is not None and self.output.done,
            self.progress,
            what="`dsarsa up` to end",
            dump=self.dump,
        )
        data = json.loads(self.out.read_text()) if self.out.exists() else None
        return self.proc.returncode, data

    def pids(self) -> dict[str, int]:
        path = self.run_dir / "pids.json"
        return json.loads(path.read_text()) if path.exists() else {}

    def dump(self) -> str:
        """up's output, then the logs: master, env and router in full, slaves' tails."""
        logs = sorted(self.run_dir.glob("*.log"), key=lambda p: (p.name.startswith("slave"), p.name))
        return "".join(self.lines) + "".join(
            f"\n--- {p.name}\n{p.read_text()[-(800 if p.name.startswith('slave') else 6000) :]}" for p in logs
        )

    def close(self) -> None:
        """Stop up if it runs, give its processes GRACE s to exit (after up, they end on
        their parent-death signal), then fail naming any still running (SIGKILLed)."""
        stuck = ""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(self.UP_STOP)
            except subprocess.TimeoutExpired:
                stuck = f"`dsarsa up` did not stop within {self.UP_STOP:g} s of SIGTERM\n"
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        left = left_behind(self.pids())
        for p in left.values():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p, signal.SIGKILL)
        assert not stuck and not left, (
            f"{stuck}processes left behind after {GRACE:g} s: {describe(left)}\n{self.dump()}"
        )


@pytest.fixture
def up(tmp_path):
    started: list[Up] = []

    def start(*flags: str, env: dict | None = None, preexec=None) -> Up:
        u = Up(tmp_path, *flags, env=env, preexec=preexec)
        started.append(u)
        return u

    yield start
    failures = []
    for u in started:  # each one stopped and checked, whatever the others did
        try:
            u.close()
        except AssertionError as exc:
            failures.append(exc)
    if failures:
        raise failures[0]


def test_a_wait_gives_up_on_a_stall_of_progress_or_at_its_cap_and_not_while_progressing():
    ticks = itertools.count()
    t0 = time.monotonic()
    assert wait_for(lambda: time.monotonic() - t0 > 0.6, lambda: next(ticks), stall=0.2)
    with pytest.raises(AssertionError, match="no progress for 0.2 s while waiting for nothing\nstate"):
        wait_for(lambda: False, lambda: 0, stall=0.2, what="nothing", dump=lambda: "state")
    with pytest.raises(AssertionError, match="still waiting for nothing after 0.4 s, though progressing"):
        wait_for(lambda: False, lambda: next(ticks), stall=0.2, cap=0.4, what="nothing")


CHILDREN = r"""
import signal, subprocess, sys
from dsarsa.deploy.up import _die_with_parent
child = ("import signal, sys, time\n"
         "signal.signal(signal.SIGTERM, {})\n"
         "print('ready', flush=True)\n"
         "time.sleep(120)\n")
procs = [subprocess.Popen([sys.executable, "-c", child.format(handler)], stdout=subprocess.PIPE, text=True,
                          preexec_fn=_die_with_parent)
         for handler in ("lambda *_: (time.sleep(1.0), sys.exit(0))", "signal.SIG_IGN")]
for p in procs:
    p.stdout.readline()
print(*(p.pid for p in procs), flush=True)
signal.pause()
"""


def test_the_left_behind_check_waits_for_exiting_children_and_names_one_that_stays():
    """Two children with up's parent-death signal: one takes a second to exit on it, one
    ignores it. Once their parent is SIGKILLed, the check waits for the first (which then
    stays a zombie, as up's children do) and names the second."""
    parent = subprocess.Popen(
        [sys.executable, "-c", CHILDREN], cwd=ROOT, stdout=subprocess.PIPE, text=True, start_new_session=True
    )
    said = Output(parent.stdout)
    wait_for(lambda: said.lines or said.done, lambda: cpu_seconds(parent.pid), what="the children to start")
    slow, stray = map(int, said.lines[0].split())
    try:
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        assert left_behind({"slow": slow, "stray": stray}, grace=0) == {"slow": slow, "stray": stray}
        assert left_behind({"slow": slow, "stray": stray}, grace=3.0) == {"stray": stray}
        assert not running(slow) and running(stray)
    finally:
        for pid in (slow, stray):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def run_equal(up, *flags: str, up_flags: tuple[str, ...] = ()) -> dict:
    u = up(*flags, *up_flags)
    rc, data = u.finish()
    assert rc == 0, u.dump()
    cfg = config(*flags)
    outputs = [run_once(cfg, r) for r in range(cfg.runs)]
    assert data["config"] == payload(cfg, outputs)["config"]
    assert standard(data) == standard(payload(cfg, outputs)), u.dump()
    assert [r["env_lags"] for r in data["runs"]] == [o.lags for o in outputs]
    return data


WMAZE = ("--world", "wmaze", "--kmax", "15", "--episodes", "10", "--runs", "1")
CLIFF_NOISY = ("--world", "cliff-noisy", "--steps", "300", "--runs", "1")


def test_dsarsa_x_kmax15_wmaze_equals_run(up):
    data = run_equal(up, *WMAZE)
    run = data["runs"][0]
    assert run["participants"] == [[0, len(run["predicted_delay"]), list(range(16))]]


def test_dsarsa_x_kmax15_cliff_noisy_equals_run_and_identifies_delay_5(up):
    data = run_equal(up, *CLIFF_NOISY)
    pd = data["runs"][0]["predicted_delay"]
    assert collections.Counter(pd[150:]).most_common(1)[0][0] == 5
    assert collections.Counter(data["runs"][0]["env_lags"][150:]).most_common(1)[0][0] == 5


def test_a_gymnasium_world_behind_the_env_service_equals_run(up):
    pytest.importorskip("gymnasium")
    data = run_equal(
        up,
        "--world",
        "gym:FrozenLake-v1:map_name=8x8,is_slippery=false",
        "--delay",
        "2",
        "--kmax",
        "4",
        "--episodes",
        "15",
        "--runs",
        "1",
    )
    assert collections.Counter(data["runs"][0]["env_lags"][100:]).most_common(1)[0][0] == 2


def test_single_learner_two_runs_equals_run(up):
    run_equal(up, "--world", "wmaze", "--algo", "sarsa", "--episodes", "5", "--runs", "2")


def test_realtime_dsarsa_x_settles_on_the_measured_delay(up):
    u = up(
        "--world",
        "cliff",
        "--delay",
        "0",
        "--kmax",
        "15",
        "--steps",
        "500",
        "--runs",
        "1",
        "--tick-ms",
        "10",
        "--link-latency-ms",
        "30",
    )
    rc, data = u.finish()
    assert rc == 0, u.dump()
    run = data["runs"][0]
    measured = collections.Counter(run["experienced_delay"][200:]).most_common(1)[0][0]
    chosen = collections.Counter(run["predicted_delay"][300:]).most_common(1)[0][0]
    assert measured >= 6  # 2 x 30 ms on the link, 10 ms ticks
    assert chosen == measured, (measured, collections.Counter(run["predicted_delay"][300:]))


GROUPED = ("--world", "cliff", "--kmax", "5", "--steps", "600", "--runs", "1")


def test_slaves_four_to_a_process_equal_run_and_each_is_a_slave_of_its_own(up, tmp_path):
    data = run_equal(up, *GROUPED, up_flags=("--slaves-per-process", "4"))
    assert data["runs"][0]["participants"] == [[0, 600, [0, 1, 2, 3, 4, 5]]]
    pids = json.loads((tmp_path / "out.run" / "pids.json").read_text())
    assert set(pids) == {"router", "env", "master", "slaves0-3", "slaves4-5"}, pids
    assert set(data["distributed"]["drops"]) >= {f"slave{k}" for k in range(6)}, data["distributed"]  # each reported
    [limits] = json.loads((tmp_path / "out.run" / "limits.json").read_text())  # each group's key its own budget
    rates = {r["key_expr"]: r["freq"] for r in limits["rules"]}
    keys = Keys(data["distributed"]["run_id"])
    assert rates[keys.answers(0, 3)] == rates[keys.answers(4, 5)] == rates[keys.obs], rates


def test_sigkill_of_one_slave_mid_run_restarts_it_and_the_runs_equal_run(up):
    """up restarts the killed slave; under wait the master holds the step until it has
    rejoined from the journal, so the runs equal dsarsa run's, participants included."""
    flags = ("--world", "cliff", "--kmax", "5", "--steps", "1200", "--runs", "1")
    u = up(*flags, "--progress-every", "200")
    u.wait_for("step 200 ")
    os.kill(u.pids()["slave3"], signal.SIGKILL)
    rc, data = u.finish()
    assert rc == 0, u.dump()
    text = "".join(u.lines)
    assert "slave3 exited with status -9; restarting it in 0.5 s (1 of 3" in text, text
    assert standard(data) == standard(reference(*flags)), u.dump()
    run = data["runs"][0]
    assert run["participants"] == [[0, 1200, [0, 1, 2, 3, 4, 5]]]
    events = data["distributed"]["events"]
    assert any("slave 3 rejoined: replayed" in e for e in events), events


def test_a_stopped_slave_is_killed_after_slave_timeout_restarted_and_the_runs_equal_run(up):
    """SIGSTOP a slave (its process lives, its lease too for a while): under wait the master
    waits --slave-timeout, then names it; up kills and restarts it; it rejoins from the
    journal. The runs equal dsarsa run's."""
    flags = ("--world", "cliff-noisy", "--kmax", "3", "--steps", "1500", "--runs", "1")
    u = up(*flags, "--progress-every", "100", "--step-timeout", "0.5", "--slave-timeout", "2")
    u.wait_for("step 300 ")
    os.kill(u.pids()["slave1"], signal.SIGSTOP)
    rc, data = u.finish()
    assert rc == 0, u.dump()
    text = "".join(u.lines)
    assert "restart slave 1" in text and "slave1 exited with status -9; restarting it" in text, text
    assert standard(data) == standard(reference(*flags)), u.dump()
    events = " | ".join(data["distributed"]["events"])
    assert "slave 1 silent for 2 s (--slave-timeout): taken out" in events, events
    assert "slave 1 rejoined: replayed" in events, events


def _stop_reading_at_300(up, tmp_path, flags, *extra):
    """`dsarsa up` with the process of slave 2 no longer reading after 300 feedbacks (fault
    injection), short deadlines, and the run finished well: (the run, its results, its
    stdout)."""
    marker = tmp_path / "stalled"
    u = up(
        *flags,
        *extra,
        "--progress-every",
        "100",
        "--step-timeout",
        "0.5",
        "--slave-timeout",
        "2",
        env={"DSARSA_FAULT_STOP_READING": f"2:300:{marker}"},
    )
    rc, data = u.finish()
    assert rc == 0, u.dump()
    assert marker.exists(), "the fault was not injected"
    return u, data, "".join(u.lines)


def test_a_slave_that_stops_reading_its_subscriber_costs_time_and_the_runs_equal_run(up, tmp_path):
    """Slave 2's process lives and keeps its token, but stops reading its subscriber
    after 300 feedbacks (fault injection), so zenoh's queue toward it fills: the master
    waits --slave-timeout, names it, up kills it (which frees the router of its link) and
    restarts it, and it rejoins. The runs equal dsarsa run's."""
    flags = ("--world", "cliff", "--kmax", "3", "--steps", "1500", "--runs", "1")
    u, data, text = _stop_reading_at_300(up, tmp_path, flags)
    assert "restart slave 2" in text and "slave2 exited with status -9; restarting it" in text, text
    assert standard(data) == standard(reference(*flags)), u.dump()
    events = " | ".join(data["distributed"]["events"])
    assert "slave 2 rejoined: replayed" in events, events


def test_sigkill_of_a_group_process_mid_run_restarts_it_its_slaves_rejoin_and_the_runs_equal_run(up):
    """Slaves 0-2 share a process: up restarts it, and the master sees each of the three
    tokens vanish and come back and replays each from the journal."""
    flags = ("--world", "cliff", "--kmax", "5", "--steps", "1200", "--runs", "1")
    u = up(*flags, "--slaves-per-process", "3", "--progress-every", "200")
    u.wait_for("step 200 ")
    os.kill(u.pids()["slaves0-2"], signal.SIGKILL)
    rc, data = u.finish()
    assert rc == 0, u.dump()
    text = "".join(u.lines)
    assert "slaves0-2 exited with status -9; restarting it in 0.5 s (1 of 3" in text, text
    assert "slaves3-5 exited" not in text, text
    assert standard(data) == standard(reference(*flags)), u.dump()
    assert data["runs"][0]["participants"] == [[0, 1200, [0, 1, 2, 3, 4, 5]]]
    events = " | ".join(data["distributed"]["events"])
    assert all(f"slave {k} rejoined: replayed" in events for k in (0, 1, 2)), events
    assert not any(f"slave {k} rejoined" in events for k in (3, 4, 5)), events


def test_a_group_that_stops_reading_is_killed_on_the_masters_word_restarted_and_the_runs_equal_run(up, tmp_path):
    """The process of slaves 2-3 stops reading (fault injection for slave 2): the master
    names its silent slaves, up kills the process hosting them and restarts it, and both
    rejoin. The runs equal dsarsa run's."""
    flags = ("--world", "cliff", "--kmax", "3", "--steps", "800", "--runs", "1")
    u, data, text = _stop_reading_at_300(up, tmp_path, flags, "--slaves-per-process", "2")
    assert "restart slave 2" in text and "slaves2-3 exited with status -9; restarting it" in text, text
    assert "slaves0-1 exited" not in text, text
    assert standard(data) == standard(reference(*flags)), u.dump()
    events = " | ".join(data["distributed"]["events"])
    assert "slave 2 rejoined: replayed" in events and "slave 3 rejoined: replayed" in events, events


def test_with_no_restarts_a_killed_slave_is_left_out_and_up_says_so(up):
    u = up(
        "--world",
        "cliff",
        "--kmax",
        "5",
        "--steps",
        "1200",
        "--runs",
        "1",
        "--progress-every",
        "200",
        "--max-restarts",
        "0",
        "--rejoin-timeout",
        "2",
    )
    u.wait_for("step 200 ")
    os.kill(u.pids()["slave3"], signal.SIGKILL)
    rc, data = u.finish()
    assert rc == 1, u.dump()  # a role failed, and up says so
    assert "slave3 exited with status -9 (log:" in "".join(u.lines)
    run = data["runs"][0]
    assert len(run["predicted_delay"]) == 1200 and data["distributed"]["error"] is None
    parts = run["participants"]
    assert parts[0][2] == [0, 1, 2, 3, 4, 5] and parts[-1][2] == [0, 1, 2, 4, 5]
    assert sum(n for _, n, _ in parts) == 1200
    assert any("slave 3 did not rejoin within 2 s" in e for e in data["distributed"]["events"])


HOSTILE = r"""
import os, sys, time, msgpack, numpy as np
from dsarsa.common.credentials import Bundle
from dsarsa.common.transport import Link, open_session
from dsarsa.common.wire import Keys, SCHEMA
keys = Keys(sys.argv[2])
link = Link("client", (sys.argv[1],), credentials=Bundle.load(sys.argv[3])) if len(sys.argv) > 3 \
    else Link("client", (sys.argv[1],))
rng = np.random.default_rng(7)
rid = keys.run_id
bad = [lambda: os.urandom(int(rng.integers(0, 60))),
       lambda: msgpack.packb([SCHEMA + 1, rid, 3, 0, 0, 1, 2]),               # wrong schema
       lambda: msgpack.packb([SCHEMA, "other-run", 3, 0, 0, 1, 2]),           # another run
       lambda: msgpack.packb([SCHEMA, rid, 3, 0, 0, 1, 99]),                  # action out of range
       lambda: msgpack.packb([SCHEMA, rid, 2, 0, 0, 1, 99, 0, 0.5]),          # k out of range
       lambda: msgpack.packb([SCHEMA, rid, 0, 0, 0, 10**6, 0, 0.0, False, False]),  # state
       lambda: msgpack.packb([SCHEMA, rid, 1, 0, "x", 1, 0, 0.0, 0, False, False]),  # types
       lambda: msgpack.packb({"not": "an envelope"})]
with open_session(link) as s:
    pubs = [s.declare_publisher(k) for k in keys.data_keys(15)]
    print("hostile ready", flush=True)
    i = 0
    while True:
        for p in pubs:
            p.put(bad[i % len(bad)]())
            i += 1
        time.sleep(0.002)   # pacing, so the run still gets the CPUs
"""


def test_hostile_publisher_leaves_results_identical_and_counts_drops(up, tmp_path):
    """A compromised slave: slave 1's own valid credentials, garbage on every data key. The
    router lets through only what slave 1 may send (its proposal, ready and report keys),
    and validation drops that; nothing reaches the env or the other slaves."""
    endpoint = free_endpoint("tls")
    flags = (*CLIFF_NOISY, "--run-id", "hostile-test", "--listen", endpoint)
    u = up(*flags)
    u.wait_for("dsarsa up: run")
    bundle = u.run_dir / "credentials" / "slave-1.json"
    hostile = subprocess.Popen(
        [sys.executable, "-c", HOSTILE, endpoint, "hostile-test", str(bundle)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    said = Output(hostile.stdout)
    try:
        wait_for(
            lambda: said.lines or said.done, lambda: cpu_seconds(hostile.pid), what="the hostile publisher to connect"
        )
        assert said.lines[:1] == ["hostile ready\n"], said.text()
        rc, data = u.finish()
    finally:
        os.killpg(hostile.pid, signal.SIGKILL)
        hostile.wait()
    assert rc == 0, u.dump()
    assert standard(data) == standard(reference(*CLIFF_NOISY))
    drops = data["distributed"]["drops"]
    assert sum(drops["master"].values()) > 0  # slave 1's keys: validation drops
    assert "env" in drops, f"the env's drop report did not reach the master: {sorted(drops)}"
    assert sum(drops["env"].values()) == 0  # the router denied the rest
    assert sum(sum(d.values()) for r, d in drops.items() if r.startswith("slave")) == 0


def test_without_a_journal_a_lost_env_ends_the_run_at_once_and_fails_clearly(up):
    u = up(
        "--world",
        "cliff",
        "--kmax",
        "3",
        "--steps",
        "5000",
        "--runs",
        "1",
        "--no-journal",
        "--progress-every",
        "200",
        "--env-timeout",
        "120",
    )
    u.wait_for("step 200 ")
    os.killpg(u.pids()["env"], signal.SIGKILL)
    t0 = time.monotonic()
    rc, data = u.finish()
    assert rc == 1
    # Its token vanishes with its link, so the master need not wait out --env-timeout.
    assert "the env service is gone" in data["distributed"]["error"]
    part = data["partial_run"]  # one entry per step whose reward came (the 200th's may not have)
    assert data["incomplete"] is True and len(part["predicted_delay"]) >= 199
    assert len(part["predicted_delay"]) == len(part["step_rewards"])
    assert "the env service is gone" in "".join(u.lines)
    assert time.monotonic() - t0 < 60, "the master waited out --env-timeout"  # half of it


FAULT = ("--world", "cliff", "--delay", "5", "--kmax", "5", "--steps", "1000", "--runs", "2")


def seeded_step(role: str) -> str:
    """The progress line at which `role` is killed: run and step drawn from a generator
    seeded by the role's name (the same every time, different per role)."""
    rng = np.random.default_rng(zlib.crc32(role.encode()))
    return f"run {rng.integers(0, 2)} step {250 * rng.integers(1, 4)} "


def killed_at(up, role: str, *flags: str) -> tuple[Up, dict]:
    """A lock-step run of FAULT whose `role` gets SIGKILL at a seeded step: up restarts
    it, it rebuilds from the journal, and the runs equal dsarsa run's."""
    u = up(*FAULT, "--progress-every", "250", *flags)
    u.wait_for(seeded_step(role))
    os.kill(u.pids()[role], signal.SIGKILL)
    rc, data = u.finish()
    assert rc == 0, u.dump()
    text = "".join(u.lines)
    assert f"{role} exited with status -9; restarting it in 0.5 s (1 of 3" in text, text
    assert standard(data) == standard(reference(*FAULT)), u.dump()
    ref = reference(*FAULT)
    cfg = config(*FAULT)
    assert [r["env_lags"] for r in data["runs"]] == [run_once(cfg, r).lags for r in range(cfg.runs)]
    assert data["config"] == ref["config"]
    return u, data


def test_sigkill_of_the_env_service_mid_run_restarts_it_and_the_runs_equal_run(up):
    u, data = killed_at(up, "env")
    events = data["distributed"]["events"]
    assert any("env service rejoined: replayed" in e for e in events), events


def test_sigkill_of_the_master_mid_run_resumes_it_from_the_journal_and_the_runs_equal_run(up):
    u, data = killed_at(up, "master")
    events = data["distributed"]["events"]
    assert any("resumed from the journal at step" in e for e in events), events
    assert len(data["runs"]) == 2 and "incomplete" not in data


def test_sigkill_of_the_router_mid_run_restarts_it_every_role_rejoins_and_the_runs_equal_run(up):
    u, data = killed_at(up, "router")
    events = data["distributed"]["events"]
    assert any("env service rejoined" in e for e in events), events


def test_a_whole_tree_killed_mid_run_is_resumed_and_the_runs_equal_run(up, tmp_path):
    """SIGKILL of every process of the run at once (dsarsa up included), a torn journal
    tail added as a kill in the middle of a write leaves one, then `dsarsa up --resume`."""
    u = up(*FAULT, "--progress-every", "250")
    u.wait_for(seeded_step("up"))
    pids = u.pids()
    for p in [u.proc.pid, *pids.values()]:
        os.kill(p, signal.SIGKILL)
    u.proc.wait()
    left = left_behind(pids)
    assert not left, f"SIGKILLed processes still running after {GRACE:g} s: {describe(left)}"
    with open(u.run_dir / "journal.dsj", "ab") as f:
        f.write(b"\x40\x00\x00\x00torn")
    r = up("--resume", str(u.run_dir))
    rc, data = r.finish()
    assert rc == 0, r.dump()
    text = "".join(r.lines)
    assert "resuming run" in text, text
    assert standard(data) == standard(reference(*FAULT)), r.dump()
    assert "torn tail of 8 byte(s)" in (u.run_dir / "master.log").read_text()
    check = subprocess.run(
        [sys.executable, "-m", "dsarsa.deploy.cli", "replay", str(u.run_dir)], capture_output=True, text=True, cwd=ROOT
    )
    assert check.returncode == 0, check.stdout + check.stderr


@pytest.mark.parametrize("cap_kib", [48, 170])  # met in run 0 (no run written yet), and in run 1
def test_a_journal_that_cannot_grow_ends_the_run_in_one_line_and_its_resume_equals_run(up, cap_kib):
    """Every process of the run may write files of at most `cap` bytes (RLIMIT_FSIZE: to
    the journal, a full disk, its next write fails with EFBIG). `dsarsa up` ends with one
    error line naming the journal, the reason and how to resume, the journal is
    whole, no temporary file is left, and `dsarsa up --resume` without the cap finishes
    the batch equal to `dsarsa run`."""
    import resource

    cap = cap_kib * 1024  # the journal holds about 134 bytes a step: 48 KiB near step 350

    def small_disk() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (cap, cap))

    u = up(*FAULT, "--progress-every", "250", preexec=small_disk)
    rc, data = u.finish()
    text = "".join(u.lines)
    assert rc == 1, u.dump()
    journal = u.run_dir / "journal.dsj"
    said = [ln for ln in u.lines if "error:" in ln]
    assert len(said) == 1, text
    assert f"journal {journal}: cannot write (File too large)" in said[0], said[0]
    assert f"resume the run: dsarsa up --resume {u.run_dir}" in said[0], said[0]
    assert said[0].count("--resume") == 1, said[0]  # up's resume command, not the master's too
    assert "Traceback" not in text and "Traceback" not in (u.run_dir / "master.log").read_text()
    assert journal.stat().st_size <= cap
    assert not [p.name for p in [*u.run_dir.iterdir(), *u.out.parent.iterdir()] if ".tmp" in p.name]
    r = up("--resume", str(u.run_dir))
    rc, data = r.finish()
    assert rc == 0, r.dump()
    assert standard(data) == standard(reference(*FAULT)), r.dump()


def test_a_master_lost_for_good_after_a_finished_run_is_said_with_how_to_resume(up):
    """The master is SIGKILLed in run 1 with no restart left (--max-restarts 0): the
    results on disk are run 0's, with no error in them, so `dsarsa up` itself says the
    master ended and how to resume, and the resume equals `dsarsa run`."""
    u = up(*FAULT, "--progress-every", "250", "--max-restarts", "0")
    u.wait_for("run 1 step 250 ")
    os.kill(u.pids()["master"], signal.SIGKILL)
    rc, data = u.finish()
    assert rc == 1 and data is not None and len(data["runs"]) == 1 and data["incomplete"], u.dump()
    said = [ln for ln in u.lines if "the master ended" in ln]
    assert said == [
        f"dsarsa up: the master ended with status -9: see {u.run_dir}/master.log; "
        f"once the cause is fixed, resume the run: dsarsa up --resume {u.run_dir}\n"
    ], "".join(u.lines)
    r = up("--resume", str(u.run_dir))
    rc, data = r.finish()
    assert rc == 0, r.dump()
    assert standard(data) == standard(reference(*FAULT)), r.dump()


def test_a_role_that_cannot_be_restarted_ends_up_in_one_line_and_the_resume_equals_run(up):
    """Slave 2's log is made a folder, then slave 2 is SIGKILLed: `dsarsa up` cannot open
    its log to restart it, says so in one line with how to resume, stops the master so it
    writes what it has, and the resume equals `dsarsa run`."""
    u = up(*FAULT, "--progress-every", "250")
    u.wait_for("run 0 step 500 ")
    log_path = u.run_dir / "slave2.log"
    log_path.rename(u.run_dir / "slave2.old.log")
    log_path.mkdir()
    os.kill(u.pids()["slave2"], signal.SIGKILL)
    rc, _ = u.finish()
    assert rc == 1, u.dump()
    said = [ln for ln in u.lines if "cannot start a process" in ln]
    assert said == [
        f"dsarsa up: cannot start a process of the run: {log_path} (Is a directory); "
        f"once the cause is fixed, resume the run: dsarsa up --resume {u.run_dir}\n"
    ], "".join(u.lines)
    log_path.rmdir()
    r = up("--resume", str(u.run_dir))
    rc, data = r.finish()
    assert rc == 0, r.dump()
    assert standard(data) == standard(reference(*FAULT)), r.dump()


def test_a_reader_that_closes_ups_stdout_costs_the_run_nothing(tmp_path):
    """`dsarsa up ... | head -1`: the reader of its stdout goes away after the first line.
    The run goes on to the end, with status 0 and runs equal to `dsarsa run`'s."""
    out = tmp_path / "out.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dsarsa.deploy.cli", "up", *FAULT, "--progress-every", "100", "--out", str(out)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().startswith(b"dsarsa up: run ")
        proc.stdout.close()  # as head does
        rc = proc.wait(HANG_CAP)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    err = proc.stderr.read().decode() if proc.stderr else ""
    assert rc == 0 and "Traceback" not in err, err
    assert standard(json.loads(out.read_text())) == standard(reference(*FAULT))


class Hosts:
    """Separate hosts for slaves: one network namespace per host, joined to this machine by a
    veth pair (10.213.X.1/24 here, 10.213.X.2/24 inside). Traffic stays on those addresses.

    Each namespace has a route only to the first host-side address, where the router listens.
    Teardown kills whatever runs in the namespaces, then deletes them (and so their veths).
    """

    def __init__(self, count: int):
        self.names: list[str] = []
        self.links: list[str] = []
        self.procs: list[subprocess.Popen] = []
        self.subnets: list[str] = []
        self.router_ip = ""
        if shutil.which("ip") is None:
            pytest.skip("multi-host test needs iproute2's `ip` (not found on PATH)")
        used = {
            line.split()[3].split("/")[0].rsplit(".", 1)[0]  # 10.213.X of each address
            for line in self.ip("-4", "-o", "addr").splitlines()
        }
        subnets = (
            f"10.213.{x}" for x in ((os.getpid() * 7 + i) % 250 + 1 for i in range(250)) if f"10.213.{x}" not in used
        )
        try:
            for h in range(1, count + 1):
                ns, link, net = f"dsarsa-h{h}-{os.getpid()}", f"dsv{os.getpid()}h{h}", next(subnets)
                self._setup("ip", "netns", "add", ns)
                self.names.append(ns)
                self.subnets.append(net)
                self._setup("ip", "link", "add", link, "type", "veth", "peer", "name", "eth0", "netns", ns)
                self.links.append(link)
                self._setup("ip", "addr", "add", f"{net}.1/24", "dev", link)
                self._setup("ip", "link", "set", link, "up")
                self._setup("ip", "-n", ns, "addr", "add", f"{net}.2/24", "dev", "eth0")
                self._setup("ip", "-n", ns, "link", "set", "eth0", "up")
                self._setup("ip", "-n", ns, "link", "set", "lo", "up")
                if not self.router_ip:
                    self.router_ip = f"{net}.1"
                else:
                    self._setup("ip", "-n", ns, "route", "add", f"{self.router_ip}/32", "via", f"{net}.1")
        except BaseException:
            self.close()
            raise

    @staticmethod
    def ip(*argv: str) -> str:
        return subprocess.run(["ip", *argv], capture_output=True, text=True, check=True).stdout

    def _setup(self, *argv: str) -> None:
        """One setup command; a refusal by the machine skips the test with its message."""
        r = subprocess.run(argv, capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(
                f"this machine refuses network namespaces: `{' '.join(argv)}` failed: {(r.stderr or r.stdout).strip()}"
            )

    def free_endpoint(self) -> str:
        with socket.socket() as s:
            s.bind((self.router_ip, 0))
            return f"tls/{self.router_ip}:{s.getsockname()[1]}"

    def start(self, host: int, argv: list[str], log: Path) -> subprocess.Popen:
        """argv (a `dsarsa` role) inside namespace `host` (0-based), its stderr into log."""
        with open(log, "wb") as f:
            proc = subprocess.Popen(
                ["ip", "netns", "exec", self.names[host], sys.executable, "-m", "dsarsa.deploy.cli", *argv],
                cwd=ROOT,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=f,
                start_new_session=True,
            )
        self.procs.append(proc)
        return proc

    def pids(self, host: int) -> set[int]:
        return {int(p) for p in self.ip("netns", "pids", self.names[host]).split()}

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + GRACE
        for proc in self.procs:
            try:
                proc.wait(max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        left = {ns: self.pids(h) for h, ns in enumerate(self.names)}
        for pids in left.values():
            for pid in pids:
                os.kill(pid, signal.SIGKILL)
        for ns in self.names:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        for link in self.links:  # gone with its namespace's end; deleted here if not
            subprocess.run(["ip", "link", "del", link], capture_output=True)
        remaining = [ns for ns in self.names if ns in self.ip("netns", "list")]
        links = self.ip("-o", "link")
        remaining += [link for link in self.links if f" {link}@" in links or f" {link}:" in links]
        self.names, self.links, self.procs = [], [], []
        assert not any(left.values()), f"processes left in the namespaces: {left}"
        assert not remaining, f"namespaces or links left: {remaining}"


@pytest.fixture
def hosts():
    started: list[Hosts] = []

    def make(count: int) -> Hosts:
        started.append(Hosts(count))
        return started[-1]

    yield make
    for h in started:
        h.close()


MULTIHOST = ("--world", "wmaze", "--kmax", "3", "--episodes", "10", "--runs", "1", "--seed", "11")


def test_slaves_in_network_namespaces_join_through_connect(up, hosts, tmp_path):
    """Slaves k=1 and k=3 run on two other hosts (network namespaces) and join through
    --connect to the router on this host's veth address; k=0 and 2 run here."""
    net = hosts(2)
    for h in range(2):  # a host of its own: only loopback and its veth end
        addrs = [line.split()[3] for line in net.ip("-n", net.names[h], "-4", "-o", "addr").splitlines()]
        assert addrs == ["127.0.0.1/8", f"{net.subnets[h]}.2/24"], addrs
    endpoint = net.free_endpoint()
    u = up(*MULTIHOST, "--run-id", "multihost", "--listen", endpoint, "--external-slaves", "1,3")
    u.wait_for("waiting for external slave(s) k=1,3")
    bundles = {}
    for k in (1, 3):  # what the README says a remote host does
        bundles[k] = tmp_path / f"slave-{k}.json"
        assert (
            main(
                [
                    "credentials",
                    "issue",
                    "--run",
                    str(u.run_dir),
                    "--role",
                    "slave",
                    "--k",
                    str(k),
                    "--out",
                    str(bundles[k]),
                ]
            )
            == 0
        )
        assert oct(bundles[k].stat().st_mode & 0o777) == "0o600"
    logs = {k: tmp_path / f"h{h + 1}-slave{k}.log" for h, k in ((0, 1), (1, 3))}
    remote = {
        k: net.start(
            h,
            ["slave", "--k", str(k), "--run-id", "multihost", "--connect", endpoint, "--credentials", str(bundles[k])],
            logs[k],
        )
        for h, k in ((0, 1), (1, 3))
    }
    rc, data = u.finish()

    def slave_logs():
        return "".join(f"\n--- {p.name}\n{p.read_text()}" for p in logs.values())

    assert rc == 0, u.dump() + slave_logs()
    wait_for(
        lambda: all(p.poll() is not None for p in remote.values()),
        lambda: tree_bytes(*logs.values()),
        stall=GRACE,
        what="the remote slaves to end on Stop",
        dump=slave_logs,
    )
    assert {k: p.returncode for k, p in remote.items()} == {1: 0, 3: 0}, slave_logs()
    assert standard(data) == standard(reference(*MULTIHOST))
    run = data["runs"][0]
    assert run["participants"] == [[0, len(run["predicted_delay"]), [0, 1, 2, 3]]]
    assert "env and 4 slave(s) present" in (u.run_dir / "master.log").read_text()
    for k, p in logs.items():  # each remote slave learned run 0 and saw the stop
        text = p.read_text()
        assert f"run 0: seed 11, dsarsa-x k={k}" in text and "stop:" in text, slave_logs()
    assert not (u.run_dir / "slave1.log").exists() and not (u.run_dir / "slave3.log").exists()


def test_external_slaves_must_be_slaves_of_the_run():
    assert parse_external("", [0, 1, 2, 3]) == [] and parse_external("3,1,3", [0, 1, 2, 3]) == [1, 3]
    assert external_processes("3,0-1,3", [0, 1, 2, 3]) == [(0, 1), (3,)]
    with pytest.raises(ConfigError, match=r"--external-slaves \[5\] are not slaves of this run"):
        parse_external("1,5", [0, 1, 2, 3])
    with pytest.raises(ConfigError, match="--external-slaves must be like 2,3 or 4-7, got '1;3'"):
        parse_external("1;3", [0, 1, 2, 3])
    with pytest.raises(ConfigError, match=r"slave\(s\) \[1\] in two processes"):
        parse_external("0-1,1-2", [0, 1, 2, 3])
    with pytest.raises(ConfigError, match="--external-slaves must be K or LO-HI .* got '2-1'"):
        parse_external("2-1", [0, 1, 2, 3])


def test_groups_are_consecutive_local_slaves_cut_at_every_external_one():
    ks = list(range(10))
    assert slave_groups(ks, [], 1) == [(k,) for k in ks]
    assert slave_groups(ks, [], 4) == [(0, 1, 2, 3), (4, 5, 6, 7), (8, 9)]
    assert slave_groups(ks, [3, 4, 9], 3) == [(0, 1, 2), (5, 6, 7), (8,)]
    assert slave_groups([3], [], 8) == [(3,)] and slave_groups(ks, ks, 2) == []
    for g in (0, 1026):
        with pytest.raises(ConfigError, match=f"--slaves-per-process must be in \\[1, 1025\\], got {g}"):
            slave_groups(ks, [], g)


def test_a_secure_runs_policy_has_a_subject_per_process_local_or_external(tmp_path):
    flags = run_credentials(tmp_path, "r1", list(range(6)), [(0, 1), (4,), (5,)], [(2, 3)], "127.0.0.1")
    acl = json.loads((tmp_path / "credentials" / "acl.json").read_text())
    assert [s["id"] for s in acl["subjects"]] == ["env", "master", "slaves-0-1", "slaves-2-3", "slave-4", "slave-5"]
    assert set(flags) == {"router", "env", "master", "slaves-0-1", "slave-4", "slave-5"}  # none for external ones
    assert Bundle.load(flags["slaves-0-1"][1]).certificate().subject.rfc4514_string() == "CN=slaves-0-1"


PAUSABLE = (
    "--world",
    "cliff",
    "--kmax",
    "3",
    "--runs",
    "1",
    "--progress-every",
    "100",
    "--step-timeout",
    "0.5",
    "--demote-after",
    "3",
    "--on-slave-loss",
    "skip",
)


def test_under_wait_a_paused_slave_costs_time_and_the_runs_equal_run(up):
    """The default in lock-step: a slave stopped for 3 s (less than its lease) is waited
    for, its feedback resent; the run then equals dsarsa run's, value for value."""
    flags = ("--world", "cliff-noisy", "--kmax", "3", "--steps", "1500", "--runs", "1")
    u = up(*flags, "--progress-every", "100", "--step-timeout", "0.5")
    u.wait_for("step 300 ")
    pid = u.pids()["slave2"]
    os.kill(pid, signal.SIGSTOP)
    time.sleep(3.0)
    os.kill(pid, signal.SIGCONT)
    rc, data = u.finish()
    assert rc == 0, u.dump()
    assert standard(data) == standard(reference(*flags)), u.dump()
    assert data["distributed"]["resent"] >= 5
    assert any("slaves [2] silent for 0.5 s" in e for e in data["distributed"]["events"])
    assert not data["runs"][0]["slave_faults"]


def pause_slave(u: Up, k: int, at: str, until: str) -> str:
    """SIGSTOP slave k once up prints `at`, SIGCONT it once up prints `until` (returned)."""
    u.wait_for(at)
    pid = u.pids()[f"slave{k}"]
    os.kill(pid, signal.SIGSTOP)
    try:
        return u.wait_for(until)
    finally:
        os.kill(pid, signal.SIGCONT)


def test_a_paused_slave_is_demoted_then_taken_back_and_costs_only_its_deadlines(up):
    """SIGSTOP a slave: after --demote-after missed deadlines the master stops waiting for
    it, so the run goes on at full speed; after SIGCONT it catches up and is waited for
    again. Its fault record is counts and spans, not one entry per step."""
    u = up(*PAUSABLE, "--steps", "4000")
    # Were it still waited for, each of those 300 steps would wait out its 0.5 s deadline,
    # and the line at step 800 would not say it is not waited for.
    line = pause_slave(u, 2, "step 500 ", "step 800 ")
    assert "slaves 4 (1 not waited for)" in line, line
    rc, data = u.finish()
    assert rc == 0, u.dump()
    run = data["runs"][0]
    faults = run["slave_faults"]["2"]
    assert faults["missed"] == 3, faults  # only the deadlines before it was demoted
    ((first, last),) = faults["demoted_spans"]
    assert 500 <= first < last < 4000 and last - first >= 250, faults
    assert set(run["slave_faults"]) == {"2"}
    parts = run["participants"]
    assert parts[0][2] == [0, 1, 2, 3] and parts[-1][2] == [0, 1, 2, 3], parts
    # The steps without slave 2 are the three missed deadlines and the span not waited for,
    # but for its last step when its answer to that very step came in time (it is then
    # taken back from the next step on, having taken part in that one unasked).
    without = [(s, n) for s, n, ks in parts if ks == [0, 1, 3]]
    assert sum(n for _, n in without) in (3 + last - first, 3 + last - first + 1), (parts, faults)
    assert sum(n for _, n, _ in parts) == 4000
    events = data["distributed"]["events"]
    assert any(f"slave 2 missed 3 deadlines in a row: not waited for from step {first}" in e for e in events), events
    assert any(f"slave 2 answers in time again: waited for from step {last + 1}" in e for e in events), events
    assert len(events) < 10, events


def test_a_slave_paused_past_its_lease_is_lost_then_rejoins_from_the_journal(up):
    """A slave stopped for longer than zenoh's lease (under skip): demoted, then waited for
    again once it is MAX_LEAD steps behind (its backlog on the bus stays bounded, so the
    router never blocks the others), then lost when its lease ends. Resumed, its session
    comes back: the master sends it Start and the run's feedback from the journal, its
    learner starts over on it, and it takes part again."""
    u = up(*PAUSABLE, "--steps", "3000")
    pause_slave(u, 2, "step 300 ", "step 1000 ")  # past the lease: going on without slave 2
    rc, data = u.finish()
    assert data["distributed"]["error"] is None, u.dump()
    run = data["runs"][0]
    assert len(run["predicted_delay"]) == 3000
    events = " | ".join(data["distributed"]["events"])
    assert "slave 2 missed 3 deadlines in a row" in events, events
    assert "steps behind: waited for again" in events, events
    assert "slave 2 lost (token gone)" in events, events
    assert "slave 2 rejoined: replayed" in events, events
    assert [0, 1, 3] in [ks for _, _, ks in run["participants"]]
    assert run["participants"][-1][2] == [0, 1, 2, 3]


def test_sigkill_of_up_takes_every_role_with_it_and_the_master_writes_what_it_has(up):
    """dsarsa up killed with SIGKILL: each role gets SIGTERM from the kernel (parent-death
    signal) and ends; the master does not die of its closed stdout but writes its results."""
    u = up("--world", "cliff", "--kmax", "3", "--steps", "200000", "--runs", "1", "--progress-every", "200")
    u.wait_for("step 400 ")
    pids = u.pids()
    os.kill(u.proc.pid, signal.SIGKILL)  # up alone, not its process group
    u.proc.wait()

    # The roles stop as on SIGTERM (the master writes its results): waited for while one
    # more of them ends or their files grow at least every GRACE s; any still running is named.
    def left():
        return {n: p for n, p in pids.items() if running(p)}

    wait_for(
        lambda: not left(),
        lambda: (len(left()), u.progress()),
        stall=GRACE,
        what="every role to end on its parent-death signal",
        dump=lambda: f"roles outlived dsarsa up: {describe(left())}\n{u.dump()}",
    )
    data = json.loads(u.out.read_text())
    assert data["distributed"]["error"] == "interrupted (SIGINT/SIGTERM)", data["distributed"]
    part = data["partial_run"]  # one entry per step whose reward came (the 400th's may not have)
    assert len(part["predicted_delay"]) >= 399 and len(part["predicted_delay"]) == len(part["step_rewards"])
    assert "BrokenPipeError" not in (u.run_dir / "master.log").read_text()


def test_up_never_shows_an_older_results_file_as_this_runs(up):
    """--out names a results file of another run; the master is killed before it writes:
    up says that this run wrote nothing, and does not print the old file's summary."""
    u = up(
        "--world",
        "cliff",
        "--kmax",
        "1",
        "--steps",
        "200000",
        "--runs",
        "1",
        "--progress-every",
        "200",
        "--max-restarts",
        "0",
    )
    old = {"config": {"algo": "sarsa", "world": "wmaze"}, "runs": [], "distributed": {"run_id": "an-older-run"}}
    u.wait_for("step 200 ")
    u.out.write_text(json.dumps(old))
    os.kill(u.pids()["master"], signal.SIGKILL)
    rc, data = u.finish()
    text = "".join(u.lines)
    assert rc == 1 and "the master wrote no results for run" in text, text
    assert "sarsa on wmaze" not in text and data == old, text


def test_a_master_still_dialling_its_router_ends_at_once_on_sigterm(tmp_path):
    """zenoh.open blocks for up to CONNECT_S while no router answers; the master must end
    on SIGTERM meanwhile (it waits for the session in short joins of a helper thread).
    Its "router" here takes the connection and never answers: once the master has
    connected, it is dialling."""
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "dsarsa.deploy.cli",
                "master",
                "--world",
                "cliff",
                "--steps",
                "10",
                "--runs",
                "1",
                "--run-id",
                "dial",
                "--insecure",
                "--connect",
                f"tcp/127.0.0.1:{silent.getsockname()[1]}",
                "--out",
                str(tmp_path / "o.json"),
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        said = Output(proc.stdout)
        try:
            wait_for(
                lambda: select.select([silent], [], [], 0)[0] or proc.poll() is not None,
                lambda: cpu_seconds(proc.pid),
                what="the master to dial",
                dump=said.text,
            )
            assert proc.poll() is None, said.text()
            proc.send_signal(signal.SIGTERM)
            t0 = time.monotonic()
            wait_for(
                lambda: proc.poll() is not None,
                lambda: cpu_seconds(proc.pid),
                what="the master to end on SIGTERM",
                dump=said.text,
            )
            took = time.monotonic() - t0
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    # A dial that SIGTERM cannot cut short lasts CONNECT_S; half of it is "at once" on any machine.
    assert proc.returncode == 130 and took < CONNECT_S / 2, (proc.returncode, took, said.text())


def test_a_clean_run_stops_every_role_on_stop_without_signals(up):
    """Every role exits on the master's Stop; up does not have to stop any (the router
    it stops itself)."""
    u = up("--world", "cliff", "--kmax", "2", "--steps", "300", "--runs", "1")
    rc, data = u.finish()
    assert rc == 0, u.dump()
    assert "did not stop on Stop" not in "".join(u.lines), u.dump()


def test_up_says_why_the_master_wrote_no_results_from_its_last_line(tmp_path):
    """dsarsa up, when the master wrote no results, names the master's own last line (the
    file it could not write, and why) from the end of a long log, or None without one."""
    from dsarsa.deploy.up import master_said

    log = tmp_path / "master.log"
    log.write_text(
        "dsarsa master: error: an older line\n"
        + "x" * 200_000
        + "\n2026 master WARNING something\n"
        + "dsarsa master: error: journal j.dsj: cannot write (No space left on device); "
        "cannot write the results to a.json (No space left on device)\n"
    )
    said = master_said(log)
    assert said == (
        "error: journal j.dsj: cannot write (No space left on device); "
        "cannot write the results to a.json (No space left on device)"
    )
    log.write_text("2026 master INFO env and 4 slave(s) present\n")
    assert master_said(log) is None and master_said(tmp_path / "missing.log") is None


@pytest.mark.parametrize("unwritten", [None, "cannot write the results to out.json (No space left on device)"])
def test_up_gives_the_masters_reason_without_the_masters_resume_hint(tmp_path, capsys, unwritten):
    """The master's last line ends with how to resume; `dsarsa up`, which says how with the
    run's folder, keeps only the reason before it. (dsarsa.master.service is imported at
    the top: its logger takes the sys.stderr of its import, which capsys would close.)"""
    from types import SimpleNamespace

    proto = SimpleNamespace(outputs=[], error="the env service is gone")
    assert ending(proto, tmp_path / "out.json", tmp_path / "j.dsj", unwritten) == 1
    [line] = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("dsarsa master: ")]
    assert "--resume" in line
    why = master_reason(line.removeprefix("dsarsa master: "), tmp_path)
    assert "--resume" not in why and why.startswith("error: the env service is gone"), why
    assert master_reason(None, tmp_path) == f"see {tmp_path}/master.log"


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (Linux)")
def test_a_role_whose_log_cannot_be_written_does_its_work_and_up_names_the_log(up, tmp_path):
    """The env's log is a full disk (every write ENOSPC): the run's results are whole and
    equal dsarsa run's; the env exits with EXIT_LOG, which up does not restart, and up
    names the log on one line and exits non-zero."""
    run = ("--world", "cliff", "--kmax", "1", "--steps", "200", "--runs", "1")
    run_dir = tmp_path / "out.run"
    run_dir.mkdir()
    (run_dir / "env.log").symlink_to("/dev/full")
    u = up(*run, "--insecure")
    rc, data = u.finish()
    text = "".join(u.lines)
    assert rc == 1 and data is not None, text
    assert standard(data) == standard(reference(*run)), text
    assert f"dsarsa up: cannot write the log(s) {run_dir}/env.log (" in text, text
    assert "env (status 4)" in text and "restarting" not in text, text
