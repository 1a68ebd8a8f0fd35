"""dSARSA(λ)k slaves (or a single learner) as a Zenoh service: one slave a process
(`dsarsa slave --k K`) or a group of consecutive slaves in one (`dsarsa slave --k LO-HI`).

Each slave holds build_learner(cfg, spaces, seed, [k]), the same slave as inside the
in-process bank, and answers each Feedback with its Proposal (Alg. 2 lines 7 and 9). It is
told its world's sizes in the master's Start and never builds a world. A group shares one
session and one subscription; to the master each of its slaves is a slave of its own (its
keys, its liveliness token, its Ready, DropReport and Replay).
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Sequence
from itertools import groupby
from operator import itemgetter
from pathlib import Path

from dsarsa.common.config import RunConfig
from dsarsa.common.control import ControlRole
from dsarsa.common.errors import require
from dsarsa.common.messages import Feedback, Proposal
from dsarsa.common.protocols import Learner, Spaces
from dsarsa.common.roles import slaves_name
from dsarsa.common.transport import DropLog, Inbox, Link, Outbox, Receiver, declare_token, open_session, role_logger
from dsarsa.common.wire import Ack, Answers, Drop, Keys, Limits, Message, Replay, Start, decode, encode
from dsarsa.slave.bank import warm_kernel
from dsarsa.slave.build import build_learner, check_learners


class SlaveService(ControlRole):
    role = "slave"

    def __init__(self, k: int, keys: Keys, out: Outbox, log, compiled: bool = False):
        self.k, self.keys, self.out, self.log = k, keys, out, log
        self.compiled = compiled  # Algorithm 1's kernel compiled (a group) or interpreted (one slave)
        self.proposal_key = keys.proposal(k)
        self.drop = DropLog(log)
        self.run = -1
        self.learner: Learner | None = None
        self.built: tuple[RunConfig, Spaces, int] | None = None  # to start over for a replay
        self.limits: Limits | None = None
        self.expect: tuple[int, int] | None = None  # (episode, step) of the next Feedback
        self.last_fb: Feedback | None = None  # the last Feedback learned, and its answer
        self.answer: Sequence[Proposal | Ack] = []
        self.replayed = 0  # Replay entries learned
        self.held: list | None = None  # in a group: where its answers wait, as (run, answer)

    def _answer(self) -> None:
        """The answers to the last Feedback learned: sent on this slave's proposal key, or,
        in a group, held for the group's one Answers message."""
        if self.held is not None:
            self.held += [(self.run, a) for a in self.answer]
            return
        for proposal in self.answer:
            self.send(self.proposal_key, proposal)

    def on_start(self, run: int, start: Start) -> None:
        cfg = self.start_config(run, start, self.learner is not None)
        if cfg is None:
            return
        if self.k not in cfg.slave_ks:
            self.log.error("run %d has slaves %s, not k=%d: sitting it out", run, cfg.slave_ks, self.k)
            return
        spaces = Spaces(*start.spaces)  # the world's sizes, from the master
        check_learners(cfg, spaces)  # the model-size rule (may refuse)
        learner = build_learner(cfg, spaces, start.seed, [self.k], compiled=self.compiled)  # Alg. 2 line 3
        self.run, self.learner = run, learner
        self.built = (cfg, spaces, start.seed)
        self.limits = Limits(spaces.n_states, spaces.n_actions, max(cfg.slave_ks), cfg.ack)
        self.expect, self.last_fb, self.answer, self.replayed = (0, 0), None, [], 0
        self.log.info("run %d: seed %d, %s k=%d", run, start.seed, cfg.algo, self.k)
        self.hello()

    def _expected(self, fb: Feedback) -> bool:
        """The next Feedback of the stream: step 0 of episode 0 for a new learner (one that
        joins a run under way is sent the stream so far, a Replay), then the next step, or
        a later episode's start."""
        if self.last_fb is None:
            return (fb.episode, fb.step) == (0, 0)
        return (fb.episode, fb.step) == self.expect or (fb.step == 0 and fb.episode > self.last_fb.episode)

    def _take(self, fb: Feedback, key: str) -> bool:
        """Learn `fb`; False (dropped, nothing learned) if the learner refuses it: a
        Feedback that is well formed and in order, but that no honest master could send
        (dSARSA(λ)R's ack of a command older than one already applied)."""
        assert self.learner is not None, "feedback is taken only once a run's learner is built"
        try:
            answer = self.learner.observe(fb)  # line 9 in, line 7 out
        except ValueError as exc:
            self.drop(Drop("refused", str(exc)), key)
            return False
        self.expect = (fb.episode, fb.step + 1)
        self.last_fb, self.answer = fb, answer
        if fb.last:  # no proposal: say it was learned
            self.answer = [Ack(fb.episode, fb.step, self.k)]
        return True

    def on_feedback(self, fb: Feedback) -> None:
        if not self._expected(fb):
            if self.last_fb == fb:  # resent by the master: answer again, learn once
                self._answer()
                return
            self.drop(
                Drop("stale", f"feedback episode {fb.episode} step {fb.step}, expected {self.expect}"),
                self.keys.feedback,
            )
            return
        if self._take(fb, self.keys.feedback):
            self._answer()

    def on_replay(self, rep: Replay) -> None:
        """The run's Feedback so far, for a slave that (re)joined mid-run (a new process, or
        one that was lost and came back): learned in order by a fresh learner, exactly as
        if it had been there, and answered only at its last entry."""
        if rep.first == 0:  # the stream from its start: a fresh learner takes it
            assert self.built is not None, "handle() passes a replay only once a run is built"
            cfg, spaces, seed = self.built
            self.learner = build_learner(cfg, spaces, seed, [self.k], compiled=self.compiled)
            self.expect, self.last_fb, self.answer, self.replayed = (0, 0), None, [], 0
        if rep.first != self.replayed:
            self.drop(
                Drop("stale", f"replay from entry {rep.first}, expected {self.replayed}"), self.keys.replay(self.k)
            )
            return
        for fb in rep.feedback:
            if not self._expected(fb):
                self.drop(
                    Drop("stale", f"replay entry episode {fb.episode} step {fb.step}, expected {self.expect}"),
                    self.keys.replay(self.k),
                )
                return
            if not self._take(fb, self.keys.replay(self.k)):
                return
            self.replayed += 1
        if rep.last:
            self.log.info("rejoined run %d after %d replayed steps", self.run, self.replayed)
            self._answer()

    def handle(self, key: str, payload: bytes) -> str | None:
        """One data message; 'stop' when the slave is done."""
        return self.receive(key, decode(payload, self.keys.run_id, self.limits))

    def receive(self, key: str, message: Message | Drop) -> str | None:
        """handle() of a message decoded already, with this slave's limits."""
        verdict, got = self.admit_message(key, message)
        if got is None:
            return verdict
        body = got.body
        if key == self.keys.feedback and type(body) is Feedback and got.run == self.run and self.learner is not None:
            self.on_feedback(body)  # the step's message
        elif type(body) is Replay and key == self.keys.replay(body.k):
            if body.k == self.k and got.run == self.run and self.learner is not None:
                self.on_replay(body)  # others' replays: not ours
        elif key == self.keys.end:
            pass
        elif self.learner is None or got.run != self.run:
            self.drop(Drop("stale", f"{type(body).__name__} for run {got.run}, at run {self.run}"), key)
        else:
            self.drop(Drop("kind", f"{type(body).__name__} on {key}"), key)
        return None


class SlaveGroup:
    """The slaves of one process, each a SlaveService exactly as alone. A message is
    decoded once for them all while their limits agree (they do once each has built its
    run), then each slave in turn takes it: a Feedback is learned and answered by each.
    Two or more slaves send their answers to one message as one Answers message on the
    group's key (one message a step into the master, not one a slave). The group is done
    once every slave has handled a Stop."""

    def __init__(self, slaves: Sequence[SlaveService]):
        require(len(slaves) > 0, "a slave group holds at least one slave, got none")
        self.slaves = list(slaves)
        self.live = list(slaves)  # those that have not handled a Stop
        first = slaves[0]
        self.run_id, self.feedback_key, self.out = first.keys.run_id, first.keys.feedback, first.out
        self.held: list[tuple[int, Proposal | Ack]] = []
        self.answers_key = first.keys.answers(first.k, slaves[-1].k) if len(slaves) > 1 else None
        if self.answers_key is not None:
            for s in self.slaves:
                s.held = self.held
        self._shared()

    def _send_held(self) -> None:
        """The answers held by the slaves, one Answers message per run they are of."""
        key = self.answers_key
        assert key is not None, "only a group of two or more holds answers"
        for run, part in groupby(self.held, key=itemgetter(0)):
            self.out.put(key, encode(self.run_id, run, Answers(tuple(a for _, a in part))))
        self.held.clear()

    def _shared(self) -> None:
        """Whether the live slaves decode with the same limits, and which."""
        limits = {s.limits for s in self.live}
        self.same = len(limits) == 1
        self.limits = next(iter(limits)) if self.same else None

    def handle(self, key: str, payload: bytes) -> str | None:
        """One data message for every live slave; 'stop' when each has handled a Stop."""
        if self.same:
            got = decode(payload, self.run_id, self.limits)  # once for the group
            verdicts = [s.receive(key, got) for s in self.live]
        else:
            verdicts = [s.handle(key, payload) for s in self.live]
        if self.held:
            self._send_held()
        if "stop" in verdicts:
            self.live = [s for s, v in zip(self.live, verdicts) if v != "stop"]
            if not self.live:
                return "stop"
        if key != self.feedback_key:  # a Start (or a Stop) may have changed the limits
            self._shared()
        return None


FAULT_ENV = "DSARSA_FAULT_STOP_READING"
"""Fault injection for the tests: K:N:MARKER makes the process hosting slave K stop
reading its subscriber (it and its tokens live on) after N live Feedback messages, once:
it makes MARKER, and a process that finds MARKER there does not stop."""


def _stop_reading_after(ks: Sequence[int]) -> tuple[int, Path] | None:
    spec = os.environ.get(FAULT_ENV, "")
    parts = spec.split(":", 2)
    if len(parts) != 3 or parts[0] not in {str(k) for k in ks} or not parts[1].isdigit():
        return None
    marker = Path(parts[2])
    if marker.exists():
        return None
    return int(parts[1]), marker


def _stall(stall, log):
    left, marker = stall
    if left > 1:
        return left - 1, marker
    marker.touch()
    log.warning("%s: no longer reading the subscriber (fault injection)", FAULT_ENV)
    signal.pause()  # alive, its tokens declared, its queue filling up: until killed


def serve(ks: Sequence[int], run_id: str, link: Link, master_timeout: float) -> int:
    """Serve run `run_id` as its slaves `ks` (consecutive; one session for them all) on
    `link` until each has handled Stop (0) or the master's absence for `master_timeout` s (1)."""
    name = slaves_name(ks)  # refuses ks that are not consecutive
    require(master_timeout > 0, f"--master-timeout must be > 0, got {master_timeout}")
    stall = _stop_reading_after(ks)
    log = role_logger(name.replace("-", "", 1))  # slave3, slaves0-7
    keys = Keys(run_id)
    with open_session(link) as session:
        inbox, out = Inbox(session, keys.to_slaves, keys.wake("slaves")), Outbox(session)
        inbox.side(keys.to_all)
        inbox.watch(keys.alive_master)
        rx = Receiver(inbox)
        # A group runs the compiled kernel: its process loads numba once for G slaves (about
        # 0.5 s, and 100 MB), which one slave's process would pay for a step it spends in zenoh.
        compiled = len(ks) > 1
        if compiled:
            warm_kernel()  # before its tokens: the master sees it present once it answers at speed
        group = SlaveGroup([SlaveService(k, keys, out, role_logger(f"slave{k}"), compiled) for k in ks])
        tokens = [declare_token(session, keys.alive_slave(k)) for k in ks]  # once subscribed
        log.info("ready on %s", keys.root)
        master_gone: float | None = time.monotonic()
        try:
            while True:
                item = rx.get(None if master_gone is None else master_gone + master_timeout)
                if item is None:
                    log.error("the master was absent for %.0f s: exiting", master_timeout)
                    return 1
                if item.alive is not None:
                    master_gone = None if item.alive else time.monotonic()
                elif group.handle(item.key, item.payload) == "stop":
                    return 0
                elif stall is not None and item.key == keys.feedback:
                    stall = _stall(stall, log)
        finally:
            for token in tokens:
                token.undeclare()
            inbox.close()
            out.close()
