"""One dSARSA(λ)k slave (or single learner) as a Zenoh service (`dsarsa slave --k K`).

It holds build_learner(cfg, spaces, seed, [k]), the same slave as inside the in-process
bank, and answers each Feedback with its Proposal (Alg. 2 lines 7 and 9). It is told its
world's sizes in the master's Start and never builds a world.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Sequence
from pathlib import Path

from dsarsa.common.config import RunConfig
from dsarsa.common.control import ControlRole
from dsarsa.common.errors import require
from dsarsa.common.messages import Feedback, Proposal
from dsarsa.common.protocols import Learner, Spaces
from dsarsa.common.transport import DropLog, Inbox, Link, Outbox, Receiver, declare_token, open_session, role_logger
from dsarsa.common.wire import Ack, Drop, Keys, Limits, Replay, Start
from dsarsa.slave.build import build_learner, check_learners


class SlaveService(ControlRole):
    role = "slave"

    def __init__(self, k: int, keys: Keys, out: Outbox, log):
        self.k, self.keys, self.out, self.log = k, keys, out, log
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

    def on_start(self, run: int, start: Start) -> None:
        cfg = self.start_config(run, start, self.learner is not None)
        if cfg is None:
            return
        if self.k not in cfg.slave_ks:
            self.log.error("run %d has slaves %s, not k=%d: sitting it out", run, cfg.slave_ks, self.k)
            return
        spaces = Spaces(*start.spaces)  # the world's sizes, from the master
        check_learners(cfg, spaces)  # the model-size rule (may refuse)
        learner = build_learner(cfg, spaces, start.seed, [self.k], compiled=False)  # Alg. 2 line 3 (may refuse)
        self.run, self.learner = run, learner
        self.built = (cfg, spaces, start.seed)
        self.limits = Limits(spaces.n_states, spaces.n_actions, max(cfg.slave_ks))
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

    def _take(self, fb: Feedback) -> None:
        assert self.learner is not None, "feedback is taken only once a run's learner is built"
        self.expect = (fb.episode, fb.step + 1)
        self.last_fb, self.answer = fb, self.learner.observe(fb)  # line 9 in, line 7 out
        if fb.last:  # no proposal: say it was learned
            self.answer = [Ack(fb.episode, fb.step, self.k)]

    def on_feedback(self, fb: Feedback) -> None:
        if not self._expected(fb):
            if self.last_fb == fb:  # resent by the master: answer again, learn once
                for proposal in self.answer:
                    self.send(self.proposal_key, proposal)
                return
            self.drop(
                Drop("stale", f"feedback episode {fb.episode} step {fb.step}, expected {self.expect}"),
                self.keys.feedback,
            )
            return
        self._take(fb)
        for proposal in self.answer:
            self.send(self.proposal_key, proposal)

    def on_replay(self, rep: Replay) -> None:
        """The run's Feedback so far, for a slave that (re)joined mid-run (a new process, or
        one that was lost and came back): learned in order by a fresh learner, exactly as
        if it had been there, and answered only at its last entry."""
        if rep.first == 0:  # the stream from its start: a fresh learner takes it
            assert self.built is not None, "handle() passes a replay only once a run is built"
            cfg, spaces, seed = self.built
            self.learner = build_learner(cfg, spaces, seed, [self.k], compiled=False)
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
            self._take(fb)
        self.replayed += len(rep.feedback)
        if rep.last:
            self.log.info("rejoined run %d after %d replayed steps", self.run, self.replayed)
            for proposal in self.answer:
                self.send(self.proposal_key, proposal)

    def handle(self, key: str, payload: bytes) -> str | None:
        verdict, got = self.admit(key, payload)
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


FAULT_ENV = "DSARSA_FAULT_STOP_READING"
"""Fault injection for the tests: K:N:MARKER makes slave K stop reading its subscriber
(its process and token live on) after N live Feedback messages, once: it makes MARKER,
and a slave that finds MARKER there does not stop."""


def _stop_reading_after(k: int) -> tuple[int, Path] | None:
    spec = os.environ.get(FAULT_ENV, "")
    parts = spec.split(":", 2)
    if len(parts) != 3 or parts[0] != str(k) or not parts[1].isdigit():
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
    signal.pause()  # alive, its token declared, its queue filling up: until killed


def serve(k: int, run_id: str, link: Link, master_timeout: float) -> int:
    """Serve run `run_id` as its slave `k` on `link` until Stop (0) or the master's absence
    for `master_timeout` s (1)."""
    require(k >= 0, f"--k must be >= 0, got {k}")
    require(master_timeout > 0, f"--master-timeout must be > 0, got {master_timeout}")
    stall = _stop_reading_after(k)
    log = role_logger(f"slave{k}")
    keys = Keys(run_id)
    with open_session(link) as session:
        inbox, out = Inbox(session, keys.to_slaves, keys.wake("slaves")), Outbox(session)
        inbox.side(keys.to_all)
        inbox.watch(keys.alive_master)
        rx = Receiver(inbox)
        svc = SlaveService(k, keys, out, log)
        token = declare_token(session, keys.alive_slave(k))  # once subscribed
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
                elif svc.handle(item.key, item.payload) == "stop":
                    return 0
                elif stall is not None and item.key == keys.feedback:
                    stall = _stall(stall, log)
        finally:
            token.undeclare()
            inbox.close()
            out.close()
