"""A compromised client on the bus: a stolen slave bundle (or, under --insecure, anyone)
floods a role key at full speed or subscribes and never reads, and the router is frozen.
In each case the run ends with status 0 and its runs equal `dsarsa run`'s.

The unit tests check what makes it so: the inbox's alarm never holds its lock while its
wake put blocks on a full channel, the router's rate limits give every role key its own
budget, and the router serves on several workers, whatever process started it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dsarsa.common.access import CONTROL_RATE, STEP_RATE, rate_limits
from dsarsa.common.transport import LEASE_MS, USER_RUNTIME, Link, _Alarm, open_session
from dsarsa.common.wire import Keys
from dsarsa.deploy.up import free_endpoint
from tests.conftest import HANG_CAP, stop, wait_for
from tests.test_distributed import reference, standard, up  # noqa: F401  (up: the fixture)

ROOT = Path(__file__).resolve().parents[1]

ATTACKER = r"""
import json, os, sys, time
from pathlib import Path
from dsarsa.common.credentials import Bundle
from dsarsa.common.transport import Link, open_session, zenoh
from dsarsa.common.wire import Keys

endpoint, run_id, bundle, master_pid = sys.argv[1:5]
plan = sys.argv[5:]  # flood SECS | sink SECS | sink end
keys = Keys(run_id)
link = Link("client", (endpoint,), (), Bundle.load(bundle) if bundle else None)

def master_alive():
    try:
        os.kill(int(master_pid), 0)
        return True
    except ProcessLookupError:
        return False

with open_session(link) as s:
    for what, secs in zip(plan[::2], plan[1::2]):
        t0 = time.monotonic()
        end = float("inf") if secs == "end" else t0 + float(secs)
        if what == "flood":  # blocking puts on the bundle's own proposal key, as fast as it goes
            pub = s.declare_publisher(keys.proposal(1), congestion_control=zenoh.CongestionControl.BLOCK)
            n = 0
            while time.monotonic() < end:
                pub.put(b"\x93\x01\x02\x03 a flood, not a message")
                n += 1
            pub.undeclare()
            alive = "alive" if master_alive() else "gone"
            print(f"flood {n} puts in {time.monotonic() - t0:.1f} s, master {alive}", flush=True)
        else:  # subscribes to every feedback with a 4-slot channel it never reads
            sub = s.declare_subscriber(keys.feedback, zenoh.handlers.FifoChannel(4))
            while time.monotonic() < end and master_alive():
                time.sleep(0.05)
            t1 = time.monotonic()
            sub.undeclare()
            print(f"sink {t1 - t0:.1f} s, closed in {time.monotonic() - t1:.2f} s", flush=True)
print("done", flush=True)
"""


def attacker(u, *plan: str, secure: bool = True) -> subprocess.Popen:
    """A client of `u`'s router with slave 1's bundle (none under --insecure), carrying
    out `plan`; its output is read when it ends."""
    head = next(ln for ln in u.lines if ln.startswith("dsarsa up: run ")).split()
    run_id, endpoint = head[3].rstrip(","), head[5].rstrip(",")
    bundle = str(u.run_dir / "credentials" / "slave-1.json") if secure else ""
    argv = [sys.executable, "-c", ATTACKER, endpoint, run_id, bundle, str(u.pids()["master"]), *plan]
    with open(u.run_dir / "attacker.log", "wb") as log:  # a file: a pipe left unread would block it
        return subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def attacked(u, proc: subprocess.Popen) -> str:
    proc.wait(timeout=HANG_CAP)
    out = (u.run_dir / "attacker.log").read_text()
    assert proc.returncode == 0 and out.rstrip().endswith("done"), out
    return out


def finished_equal(u, flags: tuple[str, ...]) -> dict:
    rc, data = u.finish()
    assert rc == 0, u.dump()
    assert standard(data) == standard(reference(*flags)), u.dump()
    return data


def losses(data: dict) -> list[str]:
    """The events of roles lost (their tokens gone): each is rebuilt by replay."""
    return [e for e in data["distributed"]["events"] if "lost (token gone)" in e]


# -- what makes it hold ----------------------------------------------------------------


def test_the_inbox_alarm_never_holds_its_lock_while_its_wake_put_blocks():
    """A flood fills a role's channel, so the alarm's wake put blocks until the loop reads;
    the loop must still get through request() to read, or the role deadlocks."""
    ringing, release = threading.Event(), threading.Event()

    def ring():
        ringing.set()
        release.wait(10.0)  # a put into a full channel

    alarm = _Alarm(ring)
    alarm.start()
    try:
        alarm.request(time.monotonic())
        assert ringing.wait(5.0)
        asked = threading.Thread(target=alarm.request, args=(time.monotonic(),), daemon=True)
        asked.start()
        asked.join(2.0)
        assert not asked.is_alive(), "request() waited for a blocked wake put"
    finally:
        release.set()
        alarm.close()


def test_the_rate_limits_give_each_role_key_its_own_budget_and_leave_the_env_report_free():
    keys = Keys("r1")
    [item] = rate_limits(keys, [0, 1, 2])
    assert item["flows"] == ["ingress"] and item["messages"] == ["put"]
    rules = {r["key_expr"]: r["freq"] for r in item["rules"]}
    assert len(rules) == len(item["rules"]) == 2 + 3 * 3  # one rule a key: no shared budget
    assert rules[keys.obs] == STEP_RATE and rules[keys.ready("env")] == CONTROL_RATE
    for k in (0, 1, 2):
        assert rules[keys.proposal(k)] == STEP_RATE
        assert rules[keys.ready(f"slave/{k}")] == rules[keys.report(f"slave/{k}")] == CONTROL_RATE
    assert keys.report("env") not in rules  # its parts come back to back
    assert not any("*" in key for key in rules)
    assert 1 / STEP_RATE < 0.5e-3  # below the bare bus's fastest round trip here
    [grouped] = rate_limits(keys, [0, 1, 2, 3], [(1, 2, 3)])  # a group's answers key has its own budget
    rules = {r["key_expr"]: r["freq"] for r in grouped["rules"]}
    assert len(rules) == 2 + 3 * 4 + 1 and rules[keys.answers(1, 3)] == STEP_RATE


OWN_RUNTIME = pytest.mark.skipif(USER_RUNTIME is not None, reason="ZENOH_RUNTIME is set: every role takes it")


@OWN_RUNTIME
def test_a_session_leaves_zenoh_runtime_as_it_found_it():
    """A role's runtime is in the environment only while its session opens, so a process
    started afterwards (dsarsa up from a test or a bench) does not take it for its user's."""
    assert "ZENOH_RUNTIME" not in os.environ
    with open_session(Link("peer", listen=(free_endpoint(),))):
        assert "ZENOH_RUNTIME" not in os.environ
    assert "ZENOH_RUNTIME" not in os.environ


def _threads(pid: int) -> set[str]:
    task = Path(f"/proc/{pid}/task")
    names = set()
    for t in task.iterdir():
        try:
            names.add((t / "comm").read_text().strip())
        except OSError:  # a thread that ended meanwhile
            pass
    return names


@OWN_RUNTIME
@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)
def test_the_router_serves_on_two_workers_even_when_its_parent_opened_a_session():
    """zenoh closes a link with SO_LINGER (10 s), so closing a client whose socket does not
    drain blocks the worker that closes it: on a single worker every other session would
    wait. The router's link pools have two workers, also when the process that started it
    had opened a role's session (and so chosen a role's single-worker runtime)."""
    with open_session(Link("peer", listen=(free_endpoint(),))):
        pass
    endpoint = free_endpoint()
    argv = [sys.executable, "-m", "dsarsa.deploy.cli", "router", "--listen", endpoint, "--insecure"]
    proc = subprocess.Popen(
        argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().startswith("ready"), "the router did not start"
        with open_session(Link("client", connect=(endpoint,))):
            wanted = {"rx-0", "rx-1", "tx-0", "tx-1"}
            wait_for(
                lambda: wanted <= _threads(proc.pid),
                lambda: sorted(_threads(proc.pid)),
                stall=10.0,
                what=f"the router's threads {sorted(wanted)}",
                dump=lambda: str(sorted(_threads(proc.pid))),
            )
    finally:
        stop(proc)


# -- attacks on a real run ----------------------------------------------------------------

RUN = ("--world", "cliff", "--delay", "3", "--kmax", "3", "--steps", "12000", "--runs", "1", "--seed", "7")
FLOOD_RUN = (*RUN[:7], "8000", *RUN[8:])
"""A run that outlasts a 5 s flood begun at step 500, with steps to spare after it."""


@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)
def test_a_stolen_slave_bundle_flooding_its_own_key_costs_no_result_and_no_token(up):  # noqa: F811
    """Slave 1's bundle floods its own proposal key with blocking puts for 5 s: status 0,
    runs equal, and no role lost its token (none was rebuilt by replay)."""
    u = up(*FLOOD_RUN, "--progress-every", "500")
    u.wait_for("step 500 ")
    out = attacked(u, attacker(u, "flood", "5"))
    data = finished_equal(u, FLOOD_RUN)
    assert "master alive" in out, f"the run ended before the flood did: lengthen FLOOD_RUN\n{out}"
    assert int(out.split("flood ")[1].split()[0]) > 10_000, out
    assert not losses(data), data["distributed"]["events"]
    assert data["distributed"]["drops"]["master"].get("malformed", 0) <= 5 * 1.2 * STEP_RATE  # held to its rate


@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)
def test_a_stolen_slave_bundle_that_floods_then_never_reads_costs_no_result(up):  # noqa: F811
    """The flood, then a subscription to the feedback that is never read, for 3 s and
    closed, then again until the run ends: status 0, runs equal, and no role lost its
    token, though the router closes the session that never reads once its lease ends
    (and says so in its log and the master's events)."""
    u = up(*RUN, "--progress-every", "500")
    u.wait_for("step 500 ")
    a = attacker(u, "flood", "5", "sink", "3", "sink", "end")
    data = finished_equal(u, RUN)
    out = attacked(u, a)
    assert out.count("sink ") == 2, out
    events = data["distributed"]["events"]
    assert not losses(data), events
    held = float(out.split("sink ")[2].split()[0])
    if held > LEASE_MS / 1000 + 2:  # its lease ended mid-run
        assert any("router: session of slave-1 closed" in e for e in events), events
        assert "session of slave-1 closed" in (u.run_dir / "router.log").read_text()


@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)
def test_a_plain_tcp_flood_under_insecure_costs_no_result(up):  # noqa: F811
    flags = (*FLOOD_RUN, "--insecure")
    u = up(*flags, "--progress-every", "500")
    u.wait_for("step 500 ")
    out = attacked(u, attacker(u, "flood", "5", secure=False))
    data = finished_equal(u, FLOOD_RUN)
    assert "master alive" in out, f"the run ended before the flood did: lengthen FLOOD_RUN\n{out}"
    assert int(out.split("flood ")[1].split()[0]) > 50_000, out  # tens of thousands a second
    assert not losses(data), data["distributed"]["events"]


@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)
def test_a_router_frozen_for_15_s_then_resumed_costs_no_result(up):  # noqa: F811
    """SIGSTOP of the router for 15 s (longer than --env-timeout and the lease), then
    SIGCONT: every role rejoins through it, or dsarsa up restarts it, and the runs equal."""
    flags = (*RUN[:7], "3000", *RUN[8:])
    u = up(*flags, "--progress-every", "250")
    u.wait_for("step 500 ")
    router = u.pids()["router"]
    os.kill(router, signal.SIGSTOP)
    time.sleep(15.0)
    try:
        os.kill(router, signal.SIGCONT)
    except ProcessLookupError:  # restarted by dsarsa up meanwhile
        pass
    data = finished_equal(u, flags)
    assert data["distributed"]["error"] is None


def test_the_router_refuses_rate_limits_that_are_not_downsampling_items_in_one_line(tmp_path, capsys):
    from dsarsa.deploy.cli import main

    for text, fragment in (
        ("{", "cannot read rate limits (JSONDecodeError)"),
        ('{"rules": []}', "must be a JSON list of zenoh downsampling items"),
        ('[{"rules": [{"key_expr": "a/b", "freq": "fast"}]}]', "zenoh refuses the rate limits"),
    ):
        p = tmp_path / "limits.json"
        p.write_text(text)
        argv = ["router", "--listen", "tcp/127.0.0.1:1", "--insecure", "--limits", str(p)]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert fragment in err and "\n" not in err, err


@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)
def test_a_router_silent_past_env_timeout_is_restarted_on_the_masters_word(up):  # noqa: F811
    """The router frozen and never resumed, --env-timeout 3 (shorter than the lease): the
    master prints `restart router`, dsarsa up kills and restarts it, every role rejoins
    from the journal, and the runs equal."""
    flags = (*RUN[:7], "3000", *RUN[8:])
    u = up(*flags, "--progress-every", "250", "--env-timeout", "3")
    u.wait_for("step 500 ")
    os.kill(u.pids()["router"], signal.SIGSTOP)
    u.wait_for("the bus is silent with every role present: restarting the router")
    u.wait_for("router exited with status -9; restarting it")
    data = finished_equal(u, flags)
    events = data["distributed"]["events"]
    assert any("with every role present: waiting on" in e for e in events), events
    assert any("env service rejoined" in e for e in events), events
