"""`dsarsa master`: Algorithm 2's master as a Zenoh service.

It drives dsarsa.master.loop.MasterLoop, the loop `dsarsa run` drives with direct calls,
answering its requests with messages, so the same seed gives the same `runs`. The master
never waits for ever: a slave that misses --step-timeout or whose token vanishes is left
out of that step (and recorded); after --demote-after missed deadlines in a row it is not
waited for at all until it answers in time again; an env silent for --env-timeout ends the
run with every result gathered so far. With --journal it appends every step to the run
journal (dsarsa.common.journal) before the step's command goes out.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from collections import Counter, deque

import numpy as np

from dsarsa.common.config import RunConfig
from dsarsa.common.errors import ConfigError, require
from dsarsa.common.journal import Header, JournalError, JournalWriter
from dsarsa.common.link import DelayedIntake
from dsarsa.common.messages import Command, Feedback, Observation, Proposal
from dsarsa.common.protocols import Spaces
from dsarsa.common.seeding import generator, run_seed
from dsarsa.common.transport import DropLog, Inbox, Link, Outbox, Receiver, declare_token, open_session, role_logger
from dsarsa.common.wire import (
    REPLAY_PART,
    Ack,
    Drop,
    DropReport,
    End,
    EnvReplay,
    EnvReport,
    EpisodeStart,
    Keys,
    Limits,
    Ready,
    Replay,
    Start,
    Stop,
    decode,
    encode,
)
from dsarsa.master.build import build_loop, build_master
from dsarsa.master.core import MasterCore
from dsarsa.master.loop import Finished
from dsarsa.master.options import MasterOptions
from dsarsa.master.replay import STANDARD, DeriveEnv, Replayer, experienced, partial_run, run_streams
from dsarsa.master.results import RunOutput, results, write_json

log = role_logger("master")

MAX_EVENTS = 100
"""Events kept in the results: the first and the last MAX_EVENTS; the rest are counted."""
MAX_SPANS = 32
"""Demotion spans kept per slave (the most recent; older ones are only counted)."""
MAX_LEAD = 500
"""Steps a demoted slave may fall behind before the master waits for it again. zenoh's
queues toward a reader that stopped fill after some thousands of messages and then block
the router for everyone; past this lead a stopped slave costs deadlines, as it did before
demotion, until its lease ends and it is lost."""
DECISIONS = 10_000
"""Decision times kept for the p50/p99 of the results: the last DECISIONS steps."""


class SlaveFaults:
    """One slave's fault record, bounded: counts, and the spans of the steps (global step
    indices, first and last) at which the master did not wait for it."""

    __slots__ = ("missed", "in_a_row", "spans", "older_spans", "heard", "stalled")

    def __init__(self):
        self.missed = 0  # deadlines missed in all
        self.in_a_row = 0  # deadlines missed since its last answer in time
        self.spans: deque[list[int]] = deque(maxlen=MAX_SPANS)  # [first, last]; last -1: open
        self.older_spans = 0
        self.heard = 0  # the master's step when it last heard from it (demoted)
        self.stalled = False  # too far behind: waited for, not demoted again until it answers

    @property
    def demoted(self) -> bool:
        return bool(self.spans) and self.spans[-1][1] < 0

    def demote(self, after: int) -> None:
        """Not waited for from the step after `after`."""
        if len(self.spans) == MAX_SPANS:
            self.older_spans += 1
        self.spans.append([after + 1, -1])
        self.heard = after

    def restore(self, last: int) -> None:
        """Waited for again after step `last`, the last one it was not waited for."""
        self.spans[-1][1] = last

    def as_json(self) -> dict:
        return {"missed": self.missed, "demoted_spans": [list(s) for s in self.spans], "older_spans": self.older_spans}


ENV = ("env", 0)
"""The env service's entry in the master's presence set."""


class Abort(Exception):
    """The run cannot go on; the message says why."""


class MasterService:
    def __init__(
        self,
        cfg: RunConfig,
        spaces: Spaces,
        keys: Keys,
        out: Outbox,
        rx: Receiver,
        opts: MasterOptions,
        journal: JournalWriter | None = None,
    ):
        self.cfg, self.spaces, self.keys, self.out, self.rx = cfg, spaces, keys, out, rx
        self.journal = journal
        self.clock = time.monotonic  # every deadline's clock (tests put a fake one)
        self.resend = opts.resend_ms / 1000.0
        self.waits = opts.on_slave_loss == "wait"
        self.journal_path = opts.journal  # where a rejoining role's stream comes from
        self.rejoins = opts.journal is not None and self.waits  # a lost env is waited for
        self.env_lost: float | None = None  # since when the env is gone or rejoining
        self.env_rejoining = False  # sent Start mid-run, awaiting its Ready
        self.env_unconfirmed = False  # sent an EnvReplay, its answer not yet in
        self.unconfirmed: set[int] = set()  # slaves sent a Replay, their answer not yet in
        # ((run, journal size), feedback, requests)
        self._streams: tuple[tuple[int, int | None], list, list] | None = None
        self.rejoin_timeout = opts.rejoin_timeout
        self.slave_timeout = opts.slave_timeout
        self.lost: dict[int, float] = {}  # members lost mid-run, awaited to rejoin: since when
        self.rejoining: set[int] = set()  # sent Start mid-run, awaiting their Ready
        self.pending_fb: Feedback | None = None  # the Feedback awaiting answers (not yet journaled)
        self.in_run = False
        self.resent = 0  # step messages sent again (answers missing)
        self.resent_steps: deque[tuple[int, int]] = deque(maxlen=64)  # feedback resent
        self.step_timeout, self.env_timeout = opts.step_timeout, opts.env_timeout
        self.ready_timeout = opts.ready_timeout
        self.latency = opts.link_latency
        self.progress_every = opts.progress_every
        self.progress_out = True  # progress lines on stdout (a pipe to dsarsa up)
        self.demote_after = opts.demote_after
        self.drop = DropLog(log)
        self.ks = cfg.slave_ks
        self.prop_keys = {k: keys.proposal(k) for k in self.ks}
        self.limits = Limits(spaces.n_states, spaces.n_actions, max(self.ks))
        self.present: set[tuple[str, int]] = set()
        self.saw_self = False  # its own token seen: its loss means the router's
        self.members: set[int] = set()  # slaves taking part in the current run
        self.run = -1
        self.stopping = False
        self.early: deque[Observation] = deque()
        self.reports: dict[str, dict] = {}
        self.events: list[str] = []  # the first MAX_EVENTS
        self.last_events: deque[str] = deque(maxlen=MAX_EVENTS)
        self.events_dropped = 0
        self.faults: dict[int, SlaveFaults] = {}
        self.demoted: set[int] = set()
        self.behind: set[int] = set()
        self.back: set[int] = set()
        self.sent: dict[tuple[int, int], float] = {}
        self.t0 = time.perf_counter()
        self.run_seed: int | None = None  # the current run's seed
        self.core: MasterCore | None = None  # the current run's core
        self.partial: tuple[MasterCore, list] | None = None  # the current run's core and participants
        self.run_t0: float | None = None  # when the current run started (perf_counter)
        # What a resumed batch was rebuilt from (the journal's fold, the finished runs'
        # outputs and extras), for the driver that resumed it.
        self.resumed: tuple[Replayer, list[RunOutput], list[dict]] | None = None

    # -- messages ------------------------------------------------------------------
    def send(self, key: str, body) -> None:
        self.out.put(key, encode(self.keys.run_id, self.run, body))

    def next_message(self, deadline: float):
        """The next valid message of this run as (key, body), a liveliness change
        handled in place (returns ('alive', None)), or None at the deadline."""
        item = self.rx.get(deadline)
        if item is None:
            return None
        if item.alive is not None:
            self.on_alive(item.key, item.alive)
            return "alive", None
        got = decode(item.payload, self.keys.run_id, self.limits)
        if isinstance(got, Drop):
            self.drop(got, item.key)
            return "drop", None
        if isinstance(got.body, DropReport):
            b = got.body
            member = "env" if b.role == "env" else f"slave/{b.k}"
            if item.key != self.keys.report(member) or (b.role == "slave" and b.k not in self.ks):
                self.drop(Drop("range", f"drop report of {b.role} {b.k} on {item.key}"), item.key)
                return "drop", None
            self.reports[member.replace("/", "")] = b.drops
            return "report", None
        if got.run != self.run:
            self.drop(Drop("stale", f"{type(got.body).__name__} of run {got.run}"), item.key)
            return "drop", None
        body = got.body
        if (
            type(body) is Ready
            and body.role == "slave"
            and body.k in self.rejoining
            and item.key == self.keys.ready(f"slave/{body.k}")
        ):
            self.replay_to(body.k)
            return "rejoin", None
        if type(body) is Ready and body.role == "env" and self.env_rejoining and item.key == self.keys.ready("env"):
            self.replay_env()
            return "rejoin", None
        return item.key, got.body

    def on_alive(self, key: str, alive: bool) -> None:
        who = self.keys.who(key)
        if who is None or (who[0] == "slave" and who[1] not in self.ks):
            return
        if alive:
            self.present.add(who)
            self.saw_self |= who[0] == "master"
        else:
            self.present.discard(who)
        name = who[0] if who[0] != "slave" else f"slave {who[1]}"
        if who == ENV and self.in_run and not self.stopping and self.rejoins:
            if not alive:
                self.env_lost, self.env_rejoining = self.clock(), False
                self.event(f"env service lost (token gone); waiting up to {self.rejoin_timeout:g} s for it to rejoin")
            else:  # restarted, or back after a router restart
                if self.env_lost is None:
                    self.env_lost = self.clock()
                self.env_rejoining = True
                self.send_start()
                self.event("env service present mid-run: sent Start, to rejoin from the journal")
        elif who[0] == "slave" and not alive and who[1] in self.members:
            self.members.discard(who[1])
            faults = self.faults.get(who[1])
            if faults is not None and faults.demoted:
                assert self.core is not None, "a slave is demoted only during a run"
                faults.restore(self.core.steps - 1)
            self.demoted.discard(who[1])
            self.behind.discard(who[1])
            if self.journal_path is not None and self.waits:
                self.lost[who[1]] = self.clock()
                self.event(
                    f"{name} lost (token gone); waiting up to {self.rejoin_timeout:g} s "
                    "for it to rejoin (--on-slave-loss wait)"
                )
            else:
                self.event(
                    f"{name} lost (token gone); going on with {len(self.members)} slave(s)"
                    + ("" if self.journal_path is None else "; it may rejoin")
                )
        elif (
            who[0] == "slave"
            and alive
            and self.in_run
            and not self.stopping
            and self.journal_path is not None
            and who[1] not in self.members
        ):
            self.rejoining.add(who[1])  # a restarted (or late) slave: Start it
            self.send_start()
            self.event(f"{name} present mid-run: sent Start, to rejoin from the journal")
        elif self.run >= 0 and who[0] != "master" and not self.stopping:
            self.event(f"{name} {'present' if alive else 'gone'}")

    def start_message(self, seed: int) -> Start:
        """Start for run seed `seed`: the config, and the world's sizes for the slaves."""
        sp = self.spaces
        return Start(seed, self.cfg.to_dict(), (sp.n_states, sp.n_actions, sp.r_max))

    def send_start(self) -> None:
        """Start for the current run, to a role that (re)joins it mid-run (the others
        answer it again from their cache)."""
        assert self.run_seed is not None, "a role (re)joins a run under way"
        self.send(self.keys.start, self.start_message(self.run_seed))

    def gone(self, what: str) -> str:
        """What vanished, or the router if this master's own token vanished with it."""
        if ("master", 0) in self.present or not self.saw_self:
            return what
        return "the router is gone (this master's own liveliness token vanished with every other)"

    def event(self, text: str) -> None:
        log.warning("%s", text)
        line = f"run {self.run} step {self.core.steps if self.run >= 0 and self.core is not None else 0}: {text}"
        if len(self.events) < MAX_EVENTS:
            self.events.append(line)
        else:
            self.events_dropped += len(self.last_events) == MAX_EVENTS
            self.last_events.append(line)

    # -- readiness (liveliness, then the Start/Ready hello) ------------------------------
    def wait_present(self) -> None:
        need = {ENV} | {("slave", k) for k in self.ks}
        deadline = self.clock() + self.ready_timeout
        while not need <= self.present:
            if self.next_message(deadline) is None:
                missing = sorted(f"{r}{'' if r == 'env' else ' ' + str(k)}" for r, k in need - self.present)
                raise Abort(f"not present after {self.ready_timeout:g} s: {', '.join(missing)}")
        log.info("env and %d slave(s) present", len(self.ks))

    def start_run(self, run: int, seed: int) -> None:
        self.run = run
        start = self.start_message(seed)
        want = {ENV} | {("slave", k) for k in self.ks if ("slave", k) in self.present}
        ready: set[tuple[str, int]] = set()
        deadline = self.clock() + self.ready_timeout
        while not want <= ready:
            self.send(self.keys.start, start)
            resend = min(deadline, self.clock() + 1.0)
            while not want <= ready:
                got = self.next_message(resend)
                if got is None:
                    break
                key, body = got
                if isinstance(body, Ready):
                    if key != self.keys.ready("env" if body.role == "env" else f"slave/{body.k}"):
                        self.drop(Drop("range", f"Ready from {body.role} {body.k} on {key}"), key)
                    else:
                        ready.add((body.role, body.k if body.role == "slave" else 0))
                want &= self.present | {ENV}
            if self.clock() >= deadline:
                break
        if ENV not in ready:
            raise Abort(f"the env service did not answer Start within {self.ready_timeout:g} s")
        self.members = {k for r, k in ready if r == "slave"}
        if not self.members:
            raise Abort("no slave answered Start")
        missing = sorted(set(self.ks) - self.members)
        if missing:
            self.event(f"slaves {missing} not ready; run {run} goes on without them")

    # -- one run (MasterLoop, answered with messages) ---------------------------------------
    def wait_obs(self, episode: int, step: int, request) -> Observation:
        """The env's Observation of (episode, step), the answer to `request` (the episode's
        start or the command of the step before), which is sent again every --resend-ms
        until it comes (the env answers a resend from its cache), for --env-timeout."""
        while self.early:
            body = self.early.popleft()
            if (body.episode, body.step) == (episode, step):
                return body
            self.drop(
                Drop("stale", f"observation {body.episode}/{body.step}, expected {episode}/{step}"), self.keys.obs
            )
        deadline = self.clock() + self.env_timeout
        again = self._resend_at(deadline)
        key_out = self.keys.episode if isinstance(request, EpisodeStart) else self.keys.cmd
        while True:
            if ENV not in self.present or self.env_rejoining:
                if not self.rejoins or self.env_lost is None:
                    raise Abort(
                        f"{self.gone('the env service is gone')} (its liveliness token vanished; "
                        f"waiting for episode {episode} step {step})"
                    )
                give_up = self.env_lost + self.rejoin_timeout
                if self.clock() >= give_up:
                    raise Abort(
                        f"the env service is gone and did not rejoin within "
                        f"{self.rejoin_timeout:g} s (waiting for episode {episode} step {step})"
                    )
                got = self.next_message(min(give_up, self.clock() + max(self.resend, 1.0)))
                deadline = self.clock() + self.env_timeout  # its silence counts from its return
                again = self._resend_at(deadline)
                if got is None:
                    if self.env_rejoining and ENV in self.present:  # its Ready may be lost
                        self.send_start()
                    continue
            else:
                got = self.next_message(again)
                if got is None:
                    if self.clock() >= deadline:
                        raise Abort(
                            f"env service silent for {self.env_timeout:g} s (waiting for episode {episode} step {step})"
                        )
                    if self.env_unconfirmed:  # a rebuilt env's replay may be lost: all again
                        self.replay_env(again=True)
                    else:
                        self.send(key_out, request)  # resend
                    self.resent += 1
                    again = self._resend_at(deadline)
                    continue
            key, body = got
            if key == self.keys.obs and isinstance(body, Observation):
                if (body.episode, body.step) == (episode, step):
                    self.env_unconfirmed = False
                    return body
                older = (body.episode, body.step) < (episode, step)
                self.drop(
                    Drop(
                        "duplicate" if older else "stale",
                        f"observation {body.episode}/{body.step}, expected {episode}/{step}",
                    ),
                    key,
                )
            elif isinstance(body, Proposal):
                if body.k in self.demoted:
                    self._heard(body)
                self.drop(self._late(body), key)

    def _resend_at(self, deadline: float) -> float:
        """When to send the awaited step message again: --resend-ms from now, not past
        the deadline."""
        return min(deadline, self.clock() + self.resend)

    def _late(self, p: Proposal) -> Drop:
        """The drop of a proposal for another step: the echo of a resent feedback, or late."""
        if (p.episode, p.step) in self.resent_steps:
            return Drop("duplicate", f"proposal of slave {p.k} for {p.episode}/{p.step}, answered")
        return Drop("late", f"proposal of slave {p.k} for {p.episode}/{p.step}")

    def collect(self, fb) -> list[Proposal]:
        """Line 7: the proposals of the members for this step, until the deadline. Demoted
        slaves are not waited for; one that answers any step within the deadline of that
        step's feedback is waited for again from the next step on. The feedback is sent
        again every --resend-ms while answers are missing (a slave answers a resend from
        its cache)."""
        episode, step = fb.episode, fb.step
        got: dict[int, Proposal] = {}
        began = self.clock()
        deadline = began + self.step_timeout
        again = self._resend_at(deadline)
        members, prop_keys, demoted = self.members, self.prop_keys, self.demoted
        self.pending_fb = fb
        size = -1
        while True:
            if len(members) != size:  # a member may leave while we wait
                size = len(members)
                wait_for = (members - demoted) or members
                have = len(wait_for & got.keys())
            if have >= len(wait_for) and not self.awaiting_rejoin():
                break
            item = self.next_message(again)
            if item is None and have >= len(wait_for):  # only a lost slave is awaited
                deadline = again = self.clock() + self.resend
                continue
            if item is None and self.clock() < deadline:
                self.send(self.keys.feedback, fb)  # resend
                self.replay_again(got.keys())
                self.resent += 1
                if not self.resent_steps or self.resent_steps[-1] != (episode, step):
                    self.resent_steps.append((episode, step))
                again = self._resend_at(deadline)
                continue
            if item is None:
                if not self.members:
                    raise Abort(self.gone("every slave is gone"))
                if got and self.waits:  # present but silent: wait on, resending
                    silent = sorted(wait_for - got.keys())
                    waited = self.clock() - began
                    if waited >= self.slave_timeout:
                        self.give_up(silent, waited)
                        continue
                    self.event(
                        f"slaves {silent} silent for {self.step_timeout:g} s at step {step}; "
                        "waiting (--on-slave-loss wait)"
                    )
                    deadline = self.clock() + self.step_timeout
                    again = self._resend_at(deadline)
                    continue
                if got:
                    break
                # Nothing at all: the run cannot choose without a proposal, so it waits on.
                deadline = self.clock() + self.step_timeout
                again = self._resend_at(deadline)
                self.event(f"no proposal for step {step} within {self.step_timeout:g} s; waiting on")
                continue
            key, body = item
            if not isinstance(body, Proposal):
                if key == self.keys.obs and isinstance(body, Observation):
                    self.early.append(body)  # real-time mode: the env runs ahead
                continue
            if key != (prop_keys.get(body.k) or self.keys.proposal(body.k)):
                self.drop(Drop("range", f"proposal of slave {body.k} on {key}"), key)
            elif (body.episode, body.step) != (episode, step):
                if body.k in demoted:
                    self._heard(body)
                self.drop(self._late(body), key)
            elif body.k in got and got[body.k] == body:
                self.drop(Drop("duplicate", f"proposal of slave {body.k}, answered again"), key)
            elif body.k in got or body.k not in members:
                self.drop(Drop("stale", f"conflicting or non-member proposal of slave {body.k}"), key)
            else:
                got[body.k] = body
                if self.unconfirmed:  # only after a rejoin
                    self.unconfirmed.discard(body.k)
                have += body.k in wait_for
                if body.k in demoted:
                    self._heard(body)
        self.pending_fb = None
        if not got:
            raise Abort(self.gone("every slave is gone"))
        self._account(step, got.keys())
        return [got[k] for k in sorted(got)]

    def streams(self) -> tuple[list, list]:
        """This run's journaled Feedback stream and requests to the env (read once per
        journal size: a role's resends within one step reuse them)."""
        at = (self.run, self.journal.size if self.journal is not None else None)
        if self._streams is None or self._streams[0] != at:
            assert self.journal_path is not None, "a role rejoins only from a journal"
            self._streams = (at, *run_streams(self.journal_path, self.run))
        return self._streams[1], self._streams[2]

    def replay_to(self, k: int, again: bool = False) -> None:
        """Slave k built its learner for this run: send it the run's Feedback so far (the
        journal's, then the one awaiting answers), and take it back among the members."""
        self.rejoining.discard(k)
        try:
            stream = list(self.streams()[0])
        except ConfigError as exc:
            self.event(f"slave {k} cannot rejoin: {exc}")
            return
        if self.pending_fb is not None:
            stream.append(self.pending_fb)
        if stream and self.pending_fb is None:  # between steps: its answer is an echo
            self.resent_steps.append((stream[-1].episode, stream[-1].step))
        for i in range(0, len(stream), REPLAY_PART):
            part = stream[i : i + REPLAY_PART]
            self.send(self.keys.replay(k), Replay(k, i, i + len(part) == len(stream), part))
        if stream:
            self.unconfirmed.add(k)
        self.lost.pop(k, None)
        self.members.add(k)
        self.faults.setdefault(k, SlaveFaults())
        if not again:
            self.event(f"slave {k} rejoined: replayed {len(stream)} feedback(s) from the journal")

    def replay_again(self, answered) -> None:
        """A resend tick: a rejoined slave that has not answered may have lost its Replay
        (publishers drop under congestion), so it is sent again, whole (idempotent: a
        Replay from entry 0 starts a fresh learner)."""
        for k in sorted(self.unconfirmed - set(answered)):
            if k in self.members:
                self.replay_to(k, again=True)

    def replay_env(self, again: bool = False) -> None:
        """The env built its core for this run: send it the run's requests so far, which
        it applies in order and answers at the last (the one now awaited, if any)."""
        self.env_rejoining, self.env_lost = False, None
        try:
            requests = self.streams()[1]
        except ConfigError as exc:
            raise Abort(f"the env service cannot rejoin: {exc}") from None
        for i in range(0, len(requests), REPLAY_PART):
            part = requests[i : i + REPLAY_PART]
            self.send(self.keys.env_replay, EnvReplay(i, i + len(part) == len(requests), part))
        self.env_unconfirmed = bool(requests)
        if not again:
            self.event(f"env service rejoined: replayed {len(requests)} request(s) from the journal")

    def give_up(self, ks, waited: float) -> None:
        """Under wait, present slaves silent for --slave-timeout (stopped, or not reading):
        taken out of the step as lost, and named on stdout for dsarsa up, which kills and
        restarts them, so that they rejoin from the journal."""
        for k in ks:
            self.members.discard(k)
            if self.journal_path is not None:
                self.lost[k] = self.clock()
            self.event(
                f"slave {k} silent for {waited:.0f} s (--slave-timeout): taken out; "
                + ("waiting for it to rejoin" if self.journal_path is not None else "going on without it")
            )
            self.say(f"restart slave {k}")

    def say(self, line: str) -> None:
        """A line on stdout, where dsarsa up reads the master (never fatal)."""
        if self.progress_out:
            try:
                print(line, flush=True)
            except (BrokenPipeError, OSError):
                self.progress_out = False
        log.info("%s", line)

    def awaiting_rejoin(self) -> bool:
        """Under wait, lost slaves hold the step until they rejoin or --rejoin-timeout ends."""
        if not (self.waits and (self.lost or self.rejoining)):
            return False
        now = self.clock()
        for k, since in sorted(self.lost.items()):
            if now - since >= self.rejoin_timeout:
                del self.lost[k]
                self.rejoining.discard(k)
                self.event(
                    f"slave {k} did not rejoin within {self.rejoin_timeout:g} s; going on "
                    f"with {len(self.members)} slave(s)"
                )
        return bool(self.lost)

    def confirm(self, fb) -> None:
        """An episode's last Feedback asks for no proposal: wait for the members' Acks,
        resending it every --resend-ms, until --step-timeout (as for a proposal)."""
        acked: set[int] = set()
        began = self.clock()
        deadline = began + self.step_timeout
        again = self._resend_at(deadline)
        self.pending_fb = fb
        while True:
            wait_for = self.members - self.demoted
            if wait_for <= acked and not self.awaiting_rejoin():
                self.pending_fb = None
                return
            item = self.next_message(again)
            if item is None:
                if self.clock() >= deadline:
                    missing = sorted(wait_for - acked)
                    self.event(
                        f"slaves {missing} did not acknowledge the last step {fb.step} of "
                        f"episode {fb.episode} within {self.step_timeout:g} s"
                        + ("; waiting (--on-slave-loss wait)" if self.waits else "")
                    )
                    if not self.waits:
                        self.pending_fb = None
                        return
                    if self.clock() - began >= self.slave_timeout:
                        self.give_up(missing, self.clock() - began)
                    deadline = self.clock() + self.step_timeout
                self.send(self.keys.feedback, fb)  # resend
                self.replay_again(acked)
                self.resent += 1
                again = self._resend_at(deadline)
                continue
            key, body = item
            if (
                isinstance(body, Ack)
                and key == self.prop_keys.get(body.k)
                and (body.episode, body.step) == (fb.episode, fb.step)
            ):
                acked.add(body.k)
                self.unconfirmed.discard(body.k)

    def _heard(self, p: Proposal) -> None:
        """A demoted slave's proposal, for any step: it is back if it came within the
        deadline of that step's feedback."""
        f = self.faults[p.k]
        assert self.core is not None, "proposals are heard during a run"
        f.heard = self.core.steps
        sent = self.sent.get((p.episode, p.step))
        if sent is not None and self.clock() - sent <= self.step_timeout:
            self.back.add(p.k)

    def _account(self, step: int, answered) -> None:
        """Each member's fault record after a step's collection (counts, not entries)."""
        if self.members <= answered and not self.behind:
            return  # the common case: all in time, none behind
        assert self.core is not None, "a step is collected during a run"
        n, back = self.core.steps, self.back
        for k in sorted(self.members):
            f = self.faults[k]
            if k in answered or k in back:
                if f.demoted:
                    f.restore(n)
                    self.demoted.discard(k)
                    self.event(f"slave {k} answers in time again: waited for from step {n + 1}")
                f.in_a_row, f.stalled = 0, False
                self.behind.discard(k)
                continue
            if f.demoted:  # not waited for: no deadline to miss
                if n - f.heard > MAX_LEAD:
                    f.restore(n)
                    f.stalled = True
                    self.demoted.discard(k)
                    self.event(
                        f"slave {k} is {n - f.heard} steps behind: waited for again from "
                        f"step {n + 1}, so that its backlog on the bus stays bounded"
                    )
                continue
            f.missed += 1
            f.in_a_row += 1
            self.behind.add(k)
            if f.in_a_row >= self.demote_after and not f.stalled:
                f.demote(n)
                self.demoted.add(k)
                self.event(f"slave {k} missed {f.in_a_row} deadlines in a row: not waited for from step {n + 1}")
            elif f.in_a_row == 1:
                self.event(f"slave {k} missed the {self.step_timeout:g} s deadline of step {step}")
        back.clear()

    def run_episodes(
        self, core: MasterCore, participants: list, decision: deque, resumed: Replayer | None = None
    ) -> None:
        """Algorithm 2's loop (MasterLoop), its requests answered with messages; with
        `resumed`, the loop rebuilt from the journal, from its next request on."""

        def track(fb, proposals, chosen) -> None:
            if chosen is None:
                return
            ks = [p.k for p in proposals]
            if participants and participants[-1][2] == ks:
                participants[-1][1] += 1
            else:
                participants.append([core.steps - 1, 1, ks])
            if core.steps % self.progress_every == 0:
                self.progress(core)

        journal = self.journal
        observers = [track] if journal is None else [journal.step, track]
        if resumed is None:
            loop = build_loop(self.cfg, core, observers)
            request: Command | EpisodeStart | Finished = loop.start()
        else:  # its journaled steps are decided: observe the rest
            assert resumed.loop is not None and resumed.request is not None, "serve() resumes a run under way"
            loop, request = resumed.loop, resumed.request
            loop.observers = tuple(observers)
        self.in_run = True
        sent = self.sent
        t_obs = 0.0  # when the observation the command answers came
        while not isinstance(request, Finished):
            if isinstance(request, EpisodeStart):
                if journal is not None:
                    journal.episode(request.episode)
                self.send(self.keys.episode, request)  # line 5
                obs = self.wait_obs(request.episode, 0, request)
            else:
                self.send(self.keys.cmd, request)  # line 8
                decision.append(time.perf_counter() - t_obs)
                obs = self.wait_obs(request.episode, request.step + 1, request)
            t_obs = time.perf_counter()
            fb = loop.on_observation(obs)
            self.send(self.keys.feedback, fb)  # line 9
            if self.demoted:  # when it went out, to judge a demoted slave's answer
                sent[(fb.episode, fb.step)] = self.clock()
                if len(sent) > MAX_LEAD:
                    del sent[next(iter(sent))]
            if fb.last:
                self.confirm(fb)
                request = loop.on_proposals([])
            else:
                request = loop.on_proposals(self.collect(fb))
        self.in_run = False

    def progress(self, core: MasterCore) -> None:
        recent = core.record.predicted_delay[-200:]
        est = Counter(recent).most_common(1)[0][0] if recent else -1
        assert self.run_t0 is not None, "progress is of a run under way"
        rate = core.steps / max(time.perf_counter() - self.run_t0, 1e-9)
        slow = len(self.demoted)
        demoted = f" ({slow} not waited for)" if slow else ""
        line = (
            f"run {self.run} step {core.steps} episode {len(core.record.episode_lengths)} "
            f"estimated delay {est} slaves {len(self.members)}{demoted} {rate:,.0f} steps/s"
        )
        if self.progress_out:
            try:
                print(line, flush=True)
            except (BrokenPipeError, OSError):  # the reader (dsarsa up) is gone: log only
                self.progress_out = False
                log.warning("stdout is closed: progress goes to this log only")
        if not self.progress_out:
            log.info("%s", line)

    def env_report(self, steps: int) -> EnvReport:
        self.send(self.keys.end, End(steps))
        # Parts are grouped by the count they claim, so a stray part cannot spoil the real set.
        groups: dict[int, dict[int, EnvReport]] = {}
        deadline = self.clock() + self.env_timeout
        every = max(1.0, self.resend)  # a report may be many parts: resend End slowly
        again = min(deadline, self.clock() + every)
        while True:
            got = self.next_message(again)
            if got is None:
                if self.clock() >= deadline:
                    raise Abort(f"no env report within {self.env_timeout:g} s")
                self.send(self.keys.end, End(steps))
                again = min(deadline, self.clock() + every)
                continue
            key, body = got
            if key == self.keys.report("env") and isinstance(body, EnvReport):
                if not len(body.lags) == len(body.command_steps) == len(body.applied_steps):
                    self.drop(Drop("range", f"env report part {body.part}: lists of unequal length"), key)
                    continue
                parts = groups.setdefault(body.parts, {})
                parts[body.part] = body  # part < parts: decode checked it
                if len(parts) == body.parts:
                    ordered = [parts[i] for i in range(body.parts)]
                    return EnvReport(
                        0,
                        1,
                        [x for p in ordered for x in p.lags],
                        [x for p in ordered for x in p.command_steps],
                        [x for p in ordered for x in p.applied_steps],
                        ordered[0].drops,
                    )

    def run_one(self, run: int, resumed: Replayer | None = None) -> tuple[RunOutput, dict]:
        """Run `run` of the batch; with `resumed`, the run as its journal left it."""
        seed = self.run_seed = run_seed(self.cfg.seed, run)
        self.partial = None
        self.core = core = build_master(self.cfg, seed) if resumed is None else resumed.core
        assert core is not None, "serve() resumes a run under way"
        self.start_run(run, seed)
        if self.journal is not None and resumed is None:
            self.journal.run(run, seed)
        self.faults = {k: SlaveFaults() for k in self.ks}
        self.demoted, self.behind = set(), set()  # members not waited for; with misses
        self.back = set()  # demoted members that answered in time
        self.sent = {}  # feedback send times, while some are demoted
        self.rx.set_link(
            DelayedIntake(self.latency, generator(seed, "link", 1)) if self.latency.active else None, (self.keys.obs,)
        )
        self.run_t0 = time.perf_counter()
        participants: list = [] if resumed is None else resumed.parts
        decision: deque[float] = deque(maxlen=DECISIONS)
        self.partial = (core, participants)
        if resumed is not None:  # every role rebuilt from the journal, then on
            self.in_run = True
            self.replay_env()
            for k in sorted(self.members):
                self.replay_to(k)
            self.event(f"resumed from the journal at step {core.steps}")
        self.run_episodes(core, participants, decision, resumed)
        elapsed = time.perf_counter() - self.run_t0
        self.progress(core)
        rep = self.env_report(core.steps)
        extra = {
            "participants": participants,
            "env_lags": rep.lags,
            "experienced_delay": experienced(rep.lags, rep.command_steps, rep.applied_steps),
            "command_steps": rep.command_steps,
            "applied_steps": rep.applied_steps,
            "env_drops": rep.drops,
            "steps_per_s": core.steps / max(elapsed, 1e-9),
            "decision_ms": {
                q: float(np.percentile(decision, int(q[1:]))) * 1000 if decision else None for q in ("p50", "p99")
            },
            "slave_faults": {str(k): f.as_json() for k, f in sorted(self.faults.items()) if f.missed},
        }
        return RunOutput(core.record, rep.lags), extra

    def stop(self, reason: str) -> None:
        """Stop every role: Stop, sent again every --resend-ms (at least 0.5 s) while the
        DropReport of a role present when Stop was first sent is missing, for 2 s (dsarsa
        up's SIGTERM comes after). The roles are taken once, at the first Stop: a role
        reports and then exits, and its token may vanish before its report is read."""
        self.members, self.stopping = set(), True
        deadline = self.clock() + 2.0
        want = {"env" if r == "env" else f"slave{k}" for r, k in self.present if r in ("env", "slave")}

        def missing() -> set[str]:
            return want - self.reports.keys()

        while True:
            self.send(self.keys.stop, Stop(reason))
            again = min(deadline, self.clock() + max(self.resend, 0.5))
            while missing() and self.next_message(again) is not None:
                pass
            if not missing() or self.clock() >= deadline:
                return


def write_results(
    cfg: RunConfig, path, outputs, extras, svc: MasterService, error: str | None, partial: dict | None
) -> dict:
    data = results(cfg, outputs + [None] * (cfg.runs - len(outputs)))
    for run, extra in zip(data["runs"], extras):
        run.update(extra)
    data["distributed"] = {
        "run_id": svc.keys.run_id,
        "slaves": svc.ks,
        "step_timeout": svc.step_timeout,
        "demote_after": svc.demote_after,
        "link_latency_ms": str(svc.latency),
        "resend_ms": svc.resend * 1000.0,
        "resent": svc.resent,
        "events": svc.events + list(svc.last_events),
        "events_not_kept": svc.events_dropped,
        "drops": {"master": svc.drop.counts, **svc.reports},
        "error": error,
    }
    if partial is not None:
        data["partial_run"] = partial
    write_json(path, data)
    return data


def resume(cfg: RunConfig, opts: MasterOptions, run_id: str, env_replay: DeriveEnv):
    """(journal writer, its fold, finished outputs, their extras) to continue the batch of
    the journal at opts.journal. A torn tail is cut; a journal of another run or config is
    refused. The finished runs are re-derived (the env's measurements by replaying its
    requests); what was measured live and cannot be re-derived (timings, drop counts) is
    taken from the results file when it holds that run."""
    if opts.journal is None or not opts.journal.is_file():
        raise ConfigError(f"--resume: no journal at {opts.journal} to resume from")
    journal, recovery = JournalWriter.open_append(opts.journal)
    if recovery.cut:
        log.warning("%s: cut", recovery.note)
    try:
        folded = Replayer(opts.journal, env_replay=env_replay)
        folded.feed(recovery.records)
        head = folded.out.header
        assert head is not None, "read() yields the header first"
        require(head.run_id == run_id, f"--resume: the journal is of run {head.run_id}, not {run_id}")
        require(
            head.config == cfg.to_dict(),
            "--resume: the journal's config is not this run's (resume with the flags the run was started with)",
        )
    except BaseException:
        journal.abandon()
        raise
    old = []
    try:
        data = json.loads(opts.out.read_text())
        if data.get("distributed", {}).get("run_id") == run_id:
            old = data.get("runs", [])
    except (OSError, ValueError, AttributeError):
        pass
    extras = []
    for i, (output, parts, (lags, cs, ap)) in enumerate(
        zip(folded.out.outputs, folded.out.participants, folded.out.env)
    ):
        live = old[i] if i < len(old) and isinstance(old[i], dict) and old[i].get("seed") == output.record.seed else {}
        extra = {k: v for k, v in live.items() if k not in STANDARD}
        extra.update(
            {
                "participants": parts,
                "env_lags": lags,
                "experienced_delay": experienced(lags, cs, ap),
                "command_steps": cs,
                "applied_steps": ap,
            }
        )
        extras.append(extra)
    n = len(folded.out.outputs)
    at = (
        f", run {folded.run} at step {folded.core.steps}" if folded.loop is not None and folded.core is not None else ""
    )
    log.info("resuming: %d finished run(s)%s", n, at)
    return journal, folded, list(folded.out.outputs), extras


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def serve(
    cfg: RunConfig, spaces: Spaces, opts: MasterOptions, run_id: str, link: Link, env_replay: DeriveEnv | None = None
) -> int:
    """Run the batch of `cfg`, in a world of `spaces`, as the master of run `run_id`; write
    opts.out; exit status. `env_replay` re-derives a finished run's env measurements when
    the master resumes (opts.resume needs it)."""
    path = opts.out
    keys = Keys(run_id)
    journal = resumed = None
    outputs, extras = [], []
    if opts.resume:
        if env_replay is None:
            raise ConfigError("--resume: the master needs the env's replay to resume")
        journal, resumed, outputs, extras = resume(cfg, opts, run_id, env_replay)
    elif opts.journal is not None:
        header = Header(
            run_id, cfg.to_dict(), cfg.seed, str(path.resolve()), time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        )
        try:
            journal = JournalWriter.create(opts.journal, header)
        except OSError as exc:
            raise ConfigError(f"--journal {str(opts.journal)!r} cannot be written ({exc.strerror or exc})") from None
    signal.signal(signal.SIGTERM, _interrupt)
    with open_session(link) as session:
        inbox, out = Inbox(session, keys.to_master, keys.wake("master")), Outbox(session)
        inbox.watch(keys.alive_any)
        svc = MasterService(cfg, spaces, keys, out, Receiver(inbox), opts, journal)
        token = declare_token(session, keys.alive_master)
        error, partial = None, None
        try:
            svc.wait_present()
            for run in range(len(outputs), cfg.runs):
                output, extra = svc.run_one(
                    run, resumed if resumed is not None and resumed.loop is not None and resumed.run == run else None
                )
                outputs.append(output)
                extras.append(extra)
                if journal is not None:
                    assert svc.core is not None, "run_one built the run's core"
                    journal.end(run, svc.core.steps, len(output.record.episode_lengths))
                write_results(cfg, path, outputs, extras, svc, None, None)
        except (Abort, JournalError, KeyboardInterrupt) as exc:
            error = "interrupted (SIGINT/SIGTERM)" if isinstance(exc, KeyboardInterrupt) else str(exc)
            if svc.partial is not None and len(outputs) < cfg.runs and svc.partial[0].steps > 0:
                partial = partial_run(cfg, *svc.partial)
        finally:
            svc.stop(error or "done")
            data = write_results(cfg, path, outputs, extras, svc, error, partial)
            if journal is not None:
                try:
                    journal.close(error)
                except JournalError as exc:
                    log.error("%s", exc)
            token.undeclare()
            inbox.close()
            out.close()
    if error:
        if error.startswith("interrupted"):
            print(
                f"dsarsa master: interrupted; wrote {len(data['runs'])} finished run(s) and the partial one to {path}",
                file=sys.stderr,
            )
            return 130
        print(f"dsarsa master: error: {error}; wrote {len(data['runs'])} finished run(s) to {path}", file=sys.stderr)
        return 1
    return 0
