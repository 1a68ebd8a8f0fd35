"""A slave process hosting a group (`dsarsa slave --k LO-HI`): its slaves answer exactly as
they would each in a process of its own, a message is decoded once for the group, and the
group is done when every slave has handled its Stop. No bus: the services' handle()."""

from __future__ import annotations

import logging

import numpy as np
import pytest

import dsarsa.slave.service as service
from dsarsa.common.config import RunConfig
from dsarsa.common.messages import NO_ACTION, Feedback
from dsarsa.common.wire import Answers, DropReport, Keys, Replay, Start, Stop, decode, encode
from dsarsa.slave.service import SlaveGroup, SlaveService

RID = "g-1"
SPACES = (10, 3, 10.0)
"""The default cliff's sizes, as the master tells them in Start."""
PROPOSALS = f"dsarsa/{RID}/master/proposal/"
log = logging.getLogger("test-slave-group")


class Out:
    def __init__(self):
        self.sent: list[tuple[str, object]] = []
        self.messages: list[tuple[str, object]] = []  # as they were put, a group's Answers whole

    def put(self, key, payload):
        got = decode(payload, RID)
        self.messages.append((key, got.body))
        if isinstance(got.body, Answers):  # as its slaves would each send them alone
            self.sent += [(Keys(RID).proposal(a.k), got.run, a) for a in got.body.items]
        else:
            self.sent.append((key, got.run, got.body))


def stream(n: int, seed: int = 3) -> list[Feedback]:
    """Episode 0 of n steps of valid feedback (the last one done), then episode 1's start."""
    rng = np.random.default_rng(seed)
    fbs = [Feedback(0, 0, NO_ACTION, 0.0, 0)]
    for step in range(1, n):
        fbs.append(Feedback(0, step, int(rng.integers(3)), float(rng.integers(-2, 3)), int(rng.integers(10))))
    fbs.append(Feedback(0, n, 1, -1.0, 9, done=True))
    fbs.append(Feedback(1, 0, NO_ACTION, 0.0, 4))
    return fbs


def messages(cfg: dict, n: int) -> list[tuple[str, bytes]]:
    keys = Keys(RID)
    start = (keys.start, encode(RID, 0, Start(7, cfg, SPACES)))
    steps = [(keys.feedback, encode(RID, 0, fb)) for fb in stream(n)]
    return [start, start, *steps[:5], steps[4], *steps[5:], (keys.stop, encode(RID, 0, Stop("done")))]


def pair(ks):
    """A group of slaves `ks` and the same slaves alone, each side sending into one Out."""
    keys, together, apart = Keys(RID), Out(), Out()
    group = SlaveGroup([SlaveService(k, keys, together, log) for k in ks])
    alone = [SlaveService(k, keys, apart, log) for k in ks]
    return group, alone, together, apart


@pytest.mark.parametrize(
    "cfg",
    [
        RunConfig(world="cliff", algo="dsarsa-x", kmax=3, steps=40).to_dict(),
        RunConfig(world="cliff", algo="dsarsa-k", k=2, steps=40).to_dict(),  # slaves 1 and 3 sit it out
    ],
    ids=["dsarsa-x", "one-k-of-the-group"],
)
def test_a_group_sends_what_its_slaves_alone_send_and_stops_when_all_have_stopped(cfg):
    group, alone, together, apart = pair([1, 2, 3])
    verdicts = []
    for key, payload in messages(cfg, 30):
        verdicts.append(group.handle(key, payload))
        for s in alone:
            s.handle(key, payload)
    assert together.sent == apart.sent
    proposals = [body for key, _, body in together.sent if key.startswith(PROPOSALS)]
    assert len(proposals) > 30  # the slaves learned and answered
    # ... in one Answers message a Feedback, on the group's key, never on a slave's
    answers = [(key, body) for key, body in together.messages if isinstance(body, Answers)]
    assert {key for key, _ in answers} == {Keys(RID).answers(1, 3)}
    assert not any(key.startswith(PROPOSALS) for key, _ in together.messages)
    feedback = [decode(p, RID).body for key, p in messages(cfg, 30) if key == Keys(RID).feedback]
    answering = [1, 2, 3] if cfg["algo"] == "dsarsa-x" else [2]  # the others sit the run out
    assert len(answers) == len(feedback)  # one a Feedback, the resent one included
    for (_, body), fb in zip(answers, feedback):  # each: one answer of each slave, to its Feedback
        assert [a.k for a in body.items] == answering, body
        assert {(a.episode, a.step) for a in body.items} == {(fb.episode, fb.step)}, (body, fb)
    reports = [(key, body) for key, _, body in together.sent if isinstance(body, DropReport)]
    assert [key for key, _ in reports] == [Keys(RID).report(f"slave/{k}") for k in (1, 2, 3)]
    assert verdicts[-1] == "stop" and set(verdicts[:-1]) == {None} and group.live == []
    assert [s.drop.counts for s in group.slaves] == [s.drop.counts for s in alone]


def test_a_message_is_decoded_once_for_the_whole_group(monkeypatch):
    calls = []

    def counted(*args):
        calls.append(args[0])
        return decode(*args)

    monkeypatch.setattr(service, "decode", counted)
    group, _, together, _ = pair(range(8))
    msgs = messages(RunConfig(world="cliff", algo="dsarsa-x", kmax=7, steps=40).to_dict(), 20)
    for key, payload in msgs:
        group.handle(key, payload)
    assert calls == [payload for _, payload in msgs]  # once each, for eight slaves
    assert sum(1 for key, _, _ in together.sent if key == Keys(RID).proposal(5)) >= 20
    feedbacks = sum(1 for key, _ in msgs if key == Keys(RID).feedback)
    assert len(together.messages) == feedbacks + 2 * 8 + 8  # one Answers a Feedback; each slave's Ready and report


def test_a_bad_message_is_dropped_and_counted_by_every_slave_of_the_group():
    group, *_ = pair([0, 1])
    keys = Keys(RID)
    assert group.handle(keys.feedback, b"\xc1") is None
    assert group.handle(keys.stop, encode("another-run", 0, Stop("not ours"))) is None
    assert [s.drop.counts for s in group.slaves] == [{"malformed": 1, "run-id": 1}] * 2
    assert group.live == group.slaves


def test_a_replay_is_learned_by_its_own_slave_of_the_group_only():
    group, alone, together, apart = pair([0, 1, 2])
    keys = Keys(RID)
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, steps=40).to_dict()
    replay = encode(RID, 0, Replay(1, 0, True, stream(12)[:10]))
    for key, payload in ((keys.start, encode(RID, 0, Start(7, cfg, SPACES))), (keys.replay(1), replay)):
        group.handle(key, payload)
        alone[1].handle(key, payload)
    answers = [(key, body) for key, _, body in together.sent if key.startswith(PROPOSALS)]
    assert answers and {key for key, _ in answers} == {keys.proposal(1)}
    assert answers == [(key, body) for key, _, body in apart.sent if key.startswith(PROPOSALS)]
    assert group.slaves[1].replayed == 10 and group.slaves[0].replayed == group.slaves[2].replayed == 0
    assert all(s.drop.counts == {} for s in group.slaves)


def test_the_fault_injection_stops_the_process_hosting_its_slave(monkeypatch, tmp_path):
    marker = tmp_path / "stalled"
    monkeypatch.setenv(service.FAULT_ENV, f"5:3:{marker}")
    assert service._stop_reading_after((4, 5, 6)) == (3, marker)
    assert service._stop_reading_after((0, 1, 2)) is None
    marker.touch()
    assert service._stop_reading_after((4, 5, 6)) is None  # once


WARM = """
import json
from dsarsa.common.config import RunConfig
from dsarsa.common.messages import NO_ACTION, Feedback
from dsarsa.common.protocols import Spaces
from dsarsa.slave.bank import warm_kernel
from dsarsa.slave.build import build_learner
from dsarsa.slave.compiled import load

kernel = load()
called = ("observe", "compact", "rehash", "predict")  # what a bank calls; the rest is inlined in them
before = [n for n in called if getattr(kernel, n).signatures]
warm_kernel()
warmed = {n: len(getattr(kernel, n).signatures) for n in called}
cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=7, steps=40).resolve()
bank = build_learner(cfg, Spaces(10, 3, 10.0), 7, [0, 1, 2], compiled=True)
for n in range(300):
    bank.observe(Feedback(0, n, NO_ACTION if n == 0 else n % 3, -1.0, (n * 7) % 10))
after = {n: len(getattr(kernel, n).signatures) for n in called}
print(json.dumps([before, warmed, after]))
"""


def test_a_groups_process_loads_the_compiled_kernel_before_its_first_feedback():
    """warm_kernel() loads the machine code of every kernel function a bank calls, with the
    argument types a run's bank uses: the run's bank then loads nothing more (numba loads a
    function's code on its first call, about 0.2 s, which would otherwise fall on the
    process's first Feedback). In a fresh process, where nothing is loaded yet."""
    import json
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", WARM], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    before, warmed, after = json.loads(proc.stdout.splitlines()[-1])
    assert before == [] and all(v >= 1 for v in warmed.values()), (before, warmed)
    assert after == warmed  # the run's bank uses the warmed code
