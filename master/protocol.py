"""Algorithm 2's master as a sans-I/O protocol over the bus (h11's model).

Messages and the time go in; messages to send, events, stdout lines and the next deadline
come out. The zenoh shell (dsarsa.master.service) only moves bytes and time:

    proto = MasterProtocol(cfg, spaces, keys, opts, drop, ...)
    proto.begin(now)
    while not proto.done:
        send(proto.take())                        # and log proto.ctx.events' new ones
        item = <the next message, or None at proto.deadline>
        proto.receive(key, payload, now) | proto.alive(key, alive, now) | proto.tick(now)

The batch is a sequence of phases, one job per module: WaitPresent and Hello (hello.py),
then per step ObsWait, Collect or Confirm (exchange.py), per run Report and at the end
Stopping (ending.py). Presence (presence.py), rejoin and replay (rejoin.py) and demotion
(faults.py) act within every phase. The run itself is MasterLoop, the loop `dsarsa run`
drives with calls, so the same seed gives the same `runs`.

The journal, when there is one, is written through the writer passed in: every step
before its command is emitted (the journal's rule), and read back through `streams` for a
role that rejoins. These are the protocol's only side effects.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from dsarsa.common.config import RunConfig
from dsarsa.common.link import DelayedIntake
from dsarsa.common.messages import Command, Feedback, Observation, Proposal
from dsarsa.common.protocols import Drops, Spaces
from dsarsa.common.seeding import generator, run_seed
from dsarsa.common.wire import (
    Ack,
    Answers,
    Drop,
    DropReport,
    EpisodeStart,
    Keys,
    Ready,
    RouterNote,
    answers_bound,
    decode,
)
from dsarsa.master.build import build_loop, build_master
from dsarsa.master.context import ENV, Abort, Context, Idle, Journal, Phase
from dsarsa.master.ending import Report, Stopping
from dsarsa.master.exchange import Collect, Confirm, ObsWait
from dsarsa.master.faults import Demotion
from dsarsa.master.hello import Hello, WaitPresent
from dsarsa.master.loop import Finished, MasterLoop
from dsarsa.master.options import MasterOptions
from dsarsa.master.outputs import RunOutput, experienced, partial_run, track
from dsarsa.master.presence import Presence
from dsarsa.master.rejoin import Rejoin, Streams

DECISIONS = 10_000
"""Decision times kept for the p50/p99 of the results: the last DECISIONS steps."""
EARLY = 1024
"""Observations kept that came before their step (real time: the env runs ahead)."""
ROUTER_NOTES = 100
"""Router notes (a session that closed mid-run) recorded as events in a batch; later ones
are dropped and counted."""


@dataclass
class Resumed:
    """A batch rebuilt from its journal: its finished runs, and the unfinished run's loop
    and next request (loop None: no run was under way)."""

    outputs: list[RunOutput]
    extras: list[dict]
    run: int = -1
    loop: MasterLoop | None = None
    request: Command | EpisodeStart | Finished | None = None
    parts: list | None = None


class MasterProtocol:
    """The master of one batch of runs (`cfg.runs`), as a state machine."""

    def __init__(
        self,
        cfg: RunConfig,
        spaces: Spaces,
        keys: Keys,
        opts: MasterOptions,
        drop: Drops,
        journal: Journal | None = None,
        streams: Streams | None = None,
        resumed: Resumed | None = None,
    ):
        self.cfg, self.opts, self.journal = cfg, opts, journal
        self.ctx = ctx = Context(cfg, spaces, keys, opts, drop)
        self.rejoin = Rejoin(ctx, streams, (lambda: journal.size) if journal is not None else (lambda: 0))
        self.presence = Presence(ctx, self.rejoin)
        self.outputs: list[RunOutput] = []
        self.extras: list[dict] = []
        self._resume: Resumed | None = None  # the journal's unfinished run, to continue
        if resumed is not None:
            self.outputs, self.extras = list(resumed.outputs), list(resumed.extras)
            self._resume = resumed if resumed.loop is not None else None
        self.phase: Phase = Idle()
        self.done = False
        self._notes = 0  # router notes recorded
        self.error: str | None = None
        self.partial: dict | None = None  # the unfinished run's results, when the batch failed
        self.loop: MasterLoop | None = None
        self.demotion: Demotion | None = None
        self.participants: list = []
        self.decision: deque[float] = deque(maxlen=DECISIONS)
        # Real-time mode: observations that came before their step, in the order they came
        # (at most EARLY: a flood of forged ones cannot grow it without bound).
        self.early: deque = deque(maxlen=EARLY)
        self.intake: DelayedIntake | None = None  # --link-latency on the env's observations
        self._resumed_run = False
        self._run_t0 = 0.0
        self._steps0 = 0  # the run's steps already taken when this master began it (a resume)
        self._elapsed = 0.0
        self._t_obs = 0.0  # when the observation the next command answers came
        self._t_cmd: float | None = None  # when the run's last command was sent
        self._longest = 0.0  # the run's longest time between two commands sent
        self._now = 0.0

    # -- the shell's side ---------------------------------------------------------------
    def begin(self, now: float) -> None:
        """Wait for the roles' tokens (the first phase)."""
        self.phase = WaitPresent(self.ctx, now)
        self._settle(now)

    def receive(self, key: str, payload: bytes, now: float) -> None:
        """A message on `key`."""
        if self.done:
            return
        self.ctx.last_heard = now
        intake = self.intake
        if intake is not None and key == self.ctx.keys.obs:
            intake.push((key, payload), now)  # held for the link's latency
            return
        try:
            phase = self.phase
            if key.startswith(self.ctx.keys.answers_prefix):  # a group's: each answer as if on its slave's own key
                answers = self._answers(key, payload)
                for slave_key, answer in answers:
                    phase.on_message(slave_key, answer, now)
                if not answers:  # dropped: the phase sees that a message came, as for any other
                    phase.on_message(key, None, now)
            else:
                phase.on_message(key, self._admit(key, payload), now)
            if phase.over(now):  # the common case, a proposal of a step still open, ends here
                self._advance(now)
        except Abort as exc:
            self._fail(str(exc), now)

    def alive(self, key: str, alive: bool, now: float) -> None:
        """A liveliness token under `key` appeared (True) or vanished (False)."""
        if self.done:
            return
        try:
            self.presence.on_alive(key, alive, now)
            self.phase.on_message(key, None, now)
        except Abort as exc:
            self._fail(str(exc), now)
            return
        self._settle(now)

    def tick(self, now: float) -> None:
        """The time is `now` (at or after `deadline`, or whenever the shell wakes)."""
        if self.done:
            return
        try:
            intake = self.intake
            if intake is not None:
                while (held := intake.pop(now)) is not None:
                    self.phase.on_message(held[0], self._admit(*held), now)
                    self._advance(now)
            self.phase.on_time(now)
            self._watch_bus(now)
        except Abort as exc:
            self._fail(str(exc), now)
            return
        self._settle(now)

    def _watch_bus(self, now: float) -> None:
        """Nothing at all on the bus for --env-timeout, not even an answer repeated from a
        role's cache, while every role of the run is present and none is awaited back, or
        while this master's own token is gone with every other (the router unreachable):
        under wait with a journal the router is the suspect (Context.silent)."""
        ctx = self.ctx
        if not (ctx.in_run and ctx.rejoins) or now - ctx.last_heard < ctx.opts.env_timeout:
            return
        roster = ctx.roster
        present = roster.present
        awaited = roster.lost or roster.rejoining or roster.env_lost is not None  # quiet by design
        everyone = not awaited and ENV in present and all(("slave", k) in present for k in roster.members)
        if everyone or (roster.saw_self and ("master", 0) not in present):
            ctx.silent(now, ctx.last_heard, f"nothing on the bus for {now - ctx.last_heard:.0f} s")

    def abort(self, reason: str, now: float) -> None:
        """End the batch for `reason` (SIGINT, a failed journal write): every role is
        stopped, and what was gathered is kept."""
        if not self.done and not self.ctx.stopping:
            self._fail(reason, now)

    @property
    def deadline(self) -> float | None:
        """When to call tick() next (None: done)."""
        if self.done:
            return None
        wake = self.phase.wake
        release = self.intake.next_release() if self.intake is not None else None
        if release is not None and release < wake:
            return release
        return None if wake == float("inf") else wake

    def take(self) -> list[tuple[str, bytes]]:
        """The messages to send, in order, as (key, payload)."""
        out = self.ctx.outgoing
        if not out:
            return out
        self.ctx.outgoing = []
        return out

    @property
    def events(self) -> list[str]:
        return self.ctx.events.kept

    # -- inputs -------------------------------------------------------------------------
    def _admit(self, key: str, payload: bytes, answers: bool = False):
        """The body of a valid message of this run, or None when it was dropped or
        handled here (a role's DropReport; the Ready of a role that rejoins). An Answers
        is valid only where `answers` says the key is a group's."""
        ctx = self.ctx
        got = decode(payload, ctx.keys.run_id, ctx.limits)
        if isinstance(got, Drop):
            ctx.drop(got, key)
            return None
        body = got.body
        if type(body) is RouterNote:
            if key != ctx.keys.router_note or self._notes >= ROUTER_NOTES:
                ctx.drop(Drop("range", f"router note on {key}, or more than {ROUTER_NOTES}"), key)
            elif ctx.in_run:  # between runs a closing session is a role's own end
                self._notes += 1
                ctx.event(f"router: {body.text}")
            return None
        if type(body) is DropReport:
            member = "env" if body.role == "env" else f"slave/{body.k}"
            if key != ctx.keys.report(member) or (body.role == "slave" and body.k not in ctx.prop_keys):
                ctx.drop(Drop("range", f"drop report of {body.role} {body.k} on {key}"), key)
            else:
                ctx.reports[member.replace("/", "")] = body.drops
            return None
        if (type(body) is Answers) != answers:  # a group's answers key carries its Answers only
            ctx.drop(Drop("range" if not answers else "kind", f"{type(body).__name__} on {key}"), key)
            return None
        if got.run != ctx.run:
            ctx.drop(Drop("stale", f"{type(body).__name__} of run {got.run}"), key)
            return None
        if type(body) is Ready:
            roster = ctx.roster
            if body.role == "slave" and body.k in roster.rejoining and key == ctx.keys.ready(f"slave/{body.k}"):
                self.rejoin.replay_to(body.k)
                return None
            if body.role == "env" and roster.env_rejoining and key == ctx.keys.ready("env"):
                self.rejoin.replay_env()
                return None
        return body

    def _answers(self, key: str, payload: bytes) -> list[tuple[str, Proposal | Ack]]:
        """A group's Answers on its key, each answer with its slave's own key. The access
        policy lets only the group LO-HI put on answers/LO-HI, so the message is taken
        only when it holds at most one answer for each of its slaves of this run, and none
        for any other; else it is dropped whole, counted once. Its size is checked before
        it is decoded: a group's message costs the master in proportion to its slaves."""
        ctx = self.ctx
        group = ctx.keys.answers_of(key)
        if group is None:
            ctx.drop(Drop("range", f"answers on {key}"), key)
            return []
        lo, hi = group
        if len(payload) > answers_bound(hi - lo + 1):
            ctx.drop(Drop("malformed", f"{len(payload)} bytes of answers on {key}"), key)
            return []
        body = self._admit(key, payload, answers=True)
        if body is None:
            return []
        ks = [a.k for a in body.items]
        prop_keys = ctx.prop_keys
        if len(set(ks)) != len(ks) or not all(lo <= k <= hi and k in prop_keys for k in ks):
            ctx.drop(Drop("range", f"answers of slaves {ks[:8]} on {key}"), key)
            return []
        return [(prop_keys[a.k], a) for a in body.items]

    # -- phases -------------------------------------------------------------------------
    def _settle(self, now: float) -> None:
        try:
            self._advance(now)
        except Abort as exc:
            self._fail(str(exc), now)

    def _advance(self, now: float) -> None:
        """Move on while the phase is over (it is: the caller asked it)."""
        self._now = now
        while not self.done and self.phase.over(now):
            self._next(now)

    def _next(self, now: float) -> None:
        phase, ctx, loop = self.phase, self.ctx, self.loop
        if isinstance(phase, Collect):
            assert loop is not None, "a step is collected within a run"
            self._request(loop.on_proposals(phase.proposals()), now)
        elif isinstance(phase, ObsWait):
            assert loop is not None and phase.obs is not None, "an observation is awaited within a run"
            self._feedback(loop, phase.obs, now)
        elif isinstance(phase, Confirm):
            assert loop is not None, "an episode's end is confirmed within a run"
            self._request(loop.on_proposals([]), now)
        elif isinstance(phase, WaitPresent):
            ctx.events.notes.append(f"env and {len(ctx.ks)} slave(s) present")
            self._start_run(len(self.outputs), now)
        elif isinstance(phase, Hello):
            self._run(now)
        elif isinstance(phase, Report):
            assert phase.report is not None, "a report is over when it is whole"
            self._finish_run(phase.report, now)
        else:
            self.done = True

    def _start_run(self, run: int, now: float) -> None:
        """Run `run`'s hello, or the end of the batch."""
        ctx = self.ctx
        if run >= self.cfg.runs:
            self.phase = Stopping(ctx, "done", now)
            return
        ctx.run = run
        ctx.run_seed = seed = run_seed(self.cfg.seed, run)
        resume = self._resume
        self._resumed_run = resume is not None and resume.run == run
        loop = resume.loop if resume is not None and self._resumed_run else None
        ctx.core = loop.core if loop is not None else build_master(self.cfg, seed)
        self.loop = None  # no partial run until its hello is over
        self.phase = Hello(ctx, seed, now)

    def _run(self, now: float) -> None:
        """The hello is over: Algorithm 2's loop, from its first request (a resumed run:
        every role rebuilt from the journal, then on from its next request)."""
        ctx, journal = self.ctx, self.journal
        core = ctx.core
        assert core is not None and ctx.run_seed is not None, "a run's hello builds its core"
        resume = self._resume if self._resumed_run else None
        if journal is not None and resume is None:
            journal.run(ctx.run, ctx.run_seed)
        self.demotion = self.rejoin.demotion = Demotion(
            ctx.ks, core, self.opts.step_timeout, self.opts.demote_after, ctx.event
        )
        latency = self.opts.link_latency
        self.intake = DelayedIntake(latency, generator(ctx.run_seed, "link", 1)) if latency.active else None
        self._run_t0 = ctx.last_heard = now
        self._steps0 = core.steps
        self.participants = [] if resume is None or resume.parts is None else resume.parts
        self.decision = deque(maxlen=DECISIONS)
        self._t_cmd, self._longest = None, 0.0
        self.early.clear()
        observers = [self._track] if journal is None else [journal.step, self._track]
        request: Command | EpisodeStart | Finished
        if resume is None:
            self.loop = build_loop(self.cfg, core, observers)
            request = self.loop.start()
        else:  # its journaled steps are decided: observe the rest
            assert resume.loop is not None and resume.request is not None, "a resumed run is under way"
            self.loop, request = resume.loop, resume.request
            self.loop.observers = tuple(observers)
            self._resume = None
        ctx.in_run = True
        if resume is not None:
            self.rejoin.replay_env()
            for k in sorted(ctx.roster.members):
                self.rejoin.replay_to(k)
            ctx.event(f"resumed from the journal at step {core.steps}")
        self._request(request, now)

    def _track(self, fb: Feedback, proposals, chosen) -> None:
        if chosen is None:
            return
        core = self.ctx.core
        assert core is not None, "observers run within a run"
        steps = core.steps
        track(self.participants, steps - 1, [p.k for p in proposals])
        if steps % self.opts.progress_every == 0:
            self._progress(self._now)

    def _request(self, request: Command | EpisodeStart | Finished, now: float) -> None:
        """Send the loop's next request (line 5 or 8) and wait for its observation."""
        ctx, demotion = self.ctx, self.demotion
        assert ctx.core is not None and demotion is not None, "requests are made within a run"
        if type(request) is Command:
            ctx.send(ctx.keys.cmd, request)  # line 8
            self.decision.append(now - self._t_obs)
            if self._t_cmd is not None:
                self._longest = max(self._longest, now - self._t_cmd)
            self._t_cmd = now
        elif type(request) is EpisodeStart:
            if self.journal is not None:
                self.journal.episode(request.episode)
            ctx.send(ctx.keys.episode, request)  # line 5
        else:
            assert type(request) is Finished, request
            ctx.in_run = False
            self._elapsed = now - self._run_t0
            self._progress(now)
            self.phase = Report(ctx, ctx.core.steps, now)
            return
        self.phase = ObsWait(ctx, self.rejoin, demotion, self.early, request, now)

    def _feedback(self, loop: MasterLoop, obs: Observation, now: float) -> None:
        """Line 9: the observation's Feedback to every slave; then their answers."""
        ctx, demotion = self.ctx, self.demotion
        assert demotion is not None, "feedback is sent within a run"
        self._t_obs = now
        fb = loop.on_observation(obs)
        ctx.send(ctx.keys.feedback, fb)  # line 9
        if demotion.demoted:
            demotion.sent_feedback(fb.episode, fb.step, now)
        if fb.last:
            self.phase = Confirm(ctx, self.rejoin, demotion, fb, now)
        else:
            self.phase = Collect(ctx, self.rejoin, demotion, self.early, fb, now)

    def _finish_run(self, rep, now: float) -> None:
        ctx = self.ctx
        core = ctx.core
        assert core is not None and self.demotion is not None, "a run ends after it began"
        decision = self.decision
        self.extras.append(
            {
                "participants": self.participants,
                "env_lags": rep.lags,
                "experienced_delay": experienced(rep.lags, rep.command_steps, rep.applied_steps),
                "command_steps": rep.command_steps,
                "applied_steps": rep.applied_steps,
                "env_drops": rep.drops,
                "steps_per_s": (core.steps - self._steps0) / max(self._elapsed, 1e-9),
                "decision_ms": {
                    q: float(np.percentile(decision, int(q[1:]))) * 1000 if decision else None for q in ("p50", "p99")
                },
                "longest_step_ms": self._longest * 1000,
                "slave_faults": self.demotion.as_json(),
            }
        )
        self.outputs.append(RunOutput(core.record, rep.lags))
        if self.journal is not None:
            self.journal.end(ctx.run, core.steps, len(core.record.episode_lengths))
        self.loop = None
        self._start_run(ctx.run + 1, now)

    def _progress(self, now: float) -> None:
        ctx = self.ctx
        core = ctx.core
        assert core is not None, "progress is of a run under way"
        recent = core.record.predicted_delay[-200:]
        est = Counter(recent).most_common(1)[0][0] if recent else -1
        rate = (core.steps - self._steps0) / max(now - self._run_t0, 1e-9)
        slow = len(self.demotion.demoted) if self.demotion is not None else 0
        demoted = f" ({slow} not waited for)" if slow else ""
        ctx.say(
            f"run {ctx.run} step {core.steps} episode {len(core.record.episode_lengths)} "
            f"estimated delay {est} slaves {len(ctx.roster.members)}{demoted} {rate:,.0f} steps/s"
        )

    def _fail(self, error: str, now: float) -> None:
        """The batch cannot go on: every finished run is kept, the unfinished one as a
        partial run, and every role is stopped."""
        if self.ctx.stopping:
            self.done = True
            return
        self.error = error
        core = self.ctx.core
        if self.loop is not None and core is not None and len(self.outputs) < self.cfg.runs and core.steps > 0:
            self.partial = partial_run(self.cfg, core, self.participants)
        self.ctx.in_run = False
        self.phase = Stopping(self.ctx, error, now)
        self._settle(now)

    # -- the results' summary -----------------------------------------------------------
    def summary(self) -> dict:
        """The results' `distributed` section."""
        ctx, opts = self.ctx, self.opts
        return {
            "run_id": ctx.keys.run_id,
            "slaves": ctx.ks,
            "step_timeout": opts.step_timeout,
            "demote_after": opts.demote_after,
            "link_latency_ms": str(opts.link_latency),
            "resend_ms": opts.resend_ms,
            "resent": ctx.resent,
            "events": ctx.events.kept,
            "events_not_kept": ctx.events.dropped,
            "drops": {"master": ctx.drop.counts, **ctx.reports},
            "error": self.error,
        }
