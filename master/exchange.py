"""One step's exchanges (Algorithm 2, lines 5-9), with their deadlines and resends.

- ObsWait: the env's Observation, the answer to the episode's start (line 5) or to the
  step's command (line 8), sent again every --resend-ms until it comes. An env present
  but silent for --env-timeout ends the run, or under wait with a journal is waited on
  (Context.silent).
- Collect: the members' proposals for a Feedback (lines 9 and 7), until --step-timeout;
  the Feedback is sent again every --resend-ms while answers are missing.
- Confirm: the members' Acks of an episode's last Feedback, which asks for no proposal.

A role answers a resend from its cache, so a lost message costs one --resend-ms.
"""

from __future__ import annotations

from collections import deque

from dsarsa.common.messages import Feedback, Observation, Proposal
from dsarsa.common.wire import Ack, Drop, EpisodeStart
from dsarsa.master.context import ENV, Abort, Context
from dsarsa.master.faults import Demotion
from dsarsa.master.rejoin import Rejoin

ENV_POLL = 1.0
"""Seconds between the checks of a lost env's rejoin (at least --resend-ms)."""


class ObsWait:
    """The Observation of (episode, step), the answer to `request`."""

    def __init__(self, ctx: Context, rejoin: Rejoin, demotion: Demotion, early: deque, request, now: float):
        self.ctx, self.rejoin, self.demotion, self.request = ctx, rejoin, demotion, request
        first = isinstance(request, EpisodeStart)
        self.at = (request.episode, 0 if first else request.step + 1)
        self.key_out = ctx.keys.episode if first else ctx.keys.cmd
        self.obs: Observation | None = None
        self.early = early
        ahead: list[Observation] = []
        while early:  # real-time mode: the env ran ahead; later ones wait for their step
            body = early.popleft()
            if (body.episode, body.step) == self.at and self.obs is None:
                self.obs = body
            elif (body.episode, body.step) > self.at:
                ahead.append(body)
            else:
                ctx.drop(Drop("stale", f"observation {body.episode}/{body.step}, expected {self.at}"), ctx.keys.obs)
        early.extend(ahead)
        self._restart(now)

    def _restart(self, now: float) -> None:
        """The env's silence counts from now."""
        self.deadline = now + self.ctx.opts.env_timeout
        self.again = self.ctx.resend_at(self.deadline, now)
        self.poll = now + max(self.ctx.resend, ENV_POLL)

    def _env_away(self) -> bool:
        roster = self.ctx.roster
        return ENV not in roster.present or roster.env_rejoining

    @property
    def wake(self) -> float:
        if self._env_away():
            lost = self.ctx.roster.env_lost
            return self.poll if lost is None else min(lost + self.ctx.opts.rejoin_timeout, self.poll)
        return self.again

    def _check_env(self, now: float) -> None:
        """A lost env ends the run, unless it is waited for (wait, with a journal) and
        --rejoin-timeout has not passed."""
        ctx = self.ctx
        roster = ctx.roster
        episode, step = self.at
        if not ctx.rejoins or roster.env_lost is None:
            raise Abort(
                f"{roster.gone('the env service is gone')} (its liveliness token vanished; "
                f"waiting for episode {episode} step {step})"
            )
        if now >= roster.env_lost + ctx.opts.rejoin_timeout:
            raise Abort(
                f"the env service is gone and did not rejoin within "
                f"{ctx.opts.rejoin_timeout:g} s (waiting for episode {episode} step {step})"
            )

    def on_message(self, key: str, body, now: float) -> None:
        ctx = self.ctx
        if self._env_away():
            self._restart(now)
        if key == ctx.keys.obs and type(body) is Observation:
            if (body.episode, body.step) == self.at:
                self.rejoin.env_unconfirmed = False
                self.obs = body
                ctx.heard()
                return
            if (body.episode, body.step) > self.at:  # real-time mode: it came before its step
                self.early.append(body)
                return
            ctx.drop(
                Drop("duplicate", f"observation {body.episode}/{body.step}, expected {self.at[0]}/{self.at[1]}"), key
            )
        elif isinstance(body, Proposal):
            if body.k in self.demotion.demoted:
                self.demotion.heard(body, now)
            ctx.drop(late(ctx, body), key)

    def on_time(self, now: float) -> None:
        ctx = self.ctx
        if self._env_away():
            self._check_env(now)
            if now >= self.poll:
                if ctx.roster.env_rejoining and ENV in ctx.roster.present:  # its Ready may be lost
                    ctx.send_start()
                self._restart(now)
            return
        if now < self.again:
            return
        if now >= self.deadline:
            timeout = ctx.opts.env_timeout
            episode, step = self.at
            ctx.silent(
                now, now - timeout, f"env service silent for {timeout:g} s (waiting for episode {episode} step {step})"
            )
            self.deadline = now + timeout
        if self.rejoin.env_unconfirmed:  # a rebuilt env's replay may be lost: all again
            self.rejoin.replay_env(again=True)
        else:
            ctx.send(self.key_out, self.request)  # resend
        ctx.resent += 1
        self.again = ctx.resend_at(self.deadline, now)

    def over(self, now: float) -> bool:
        if self.obs is not None:
            return True
        if self._env_away():
            self._check_env(now)
        return False


def late(ctx: Context, p: Proposal) -> Drop:
    """The drop of a proposal for another step: the echo of a resent feedback, or late."""
    if (p.episode, p.step) in ctx.resent_steps:
        return Drop("duplicate", f"proposal of slave {p.k} for {p.episode}/{p.step}, answered")
    return Drop("late", f"proposal of slave {p.k} for {p.episode}/{p.step}")


class Collect:
    """Line 7: the members' proposals for `fb`, until the deadline. Demoted slaves are not
    waited for; a lost slave is, under wait, until it rejoins or --rejoin-timeout ends. A
    present slave silent for --step-timeout is waited for under wait (until
    --slave-timeout), and left out under skip."""

    def __init__(self, ctx: Context, rejoin: Rejoin, demotion: Demotion, early: deque, fb: Feedback, now: float):
        self.ctx, self.rejoin, self.demotion, self.early, self.fb = ctx, rejoin, demotion, early, fb
        self.at = (fb.episode, fb.step)
        self.got: dict[int, Proposal] = {}
        self.began = now  # since when the silent are silent (a rejoin starts it again)
        self._joins = ctx.roster.joins
        self.deadline = now + ctx.opts.step_timeout
        self.wake = ctx.resend_at(self.deadline, now)
        self.finished = False
        # The sets this phase reads on every proposal (each is changed in place, never replaced,
        # while a step is collected).
        self._members, self._demoted, self._prop_keys = ctx.roster.members, demotion.demoted, ctx.prop_keys
        self._size = -1  # the members' count that _wait_for and _have were taken at
        self._wait_for: set[int] = set()
        self._have = 0
        rejoin.pending_fb = fb

    def _waiting_for(self) -> set[int]:
        members = self._members
        if len(members) != self._size:  # a member may leave or join while we wait
            self._size = len(members)
            self._wait_for = (members - self._demoted) or set(members)
            self._have = len(self._wait_for & self.got.keys())
        return self._wait_for

    def _have_all(self) -> bool:
        return self._have >= len(self._waiting_for())

    def on_message(self, key: str, body, now: float) -> None:
        if type(body) is not Proposal:
            if key == self.ctx.keys.obs and type(body) is Observation:
                self.early.append(body)  # real-time mode: the env runs ahead
            return
        k, got = body.k, self.got
        if (
            body.step == self.at[1]
            and k not in got
            and key == self._prop_keys.get(k)
            and k in self._members
            and body.episode == self.at[0]
        ):  # the common case: a member's first answer to this step, on its key
            wait_for = self._waiting_for()
            if not got:
                self.ctx.heard()
            got[k] = body
            self._have += k in wait_for
            if self.rejoin.unconfirmed:  # only after a rejoin
                self.rejoin.unconfirmed.discard(k)
            if k in self._demoted:
                self.demotion.heard(body, now)
            return
        ctx = self.ctx
        if key != self._prop_keys.get(k):
            ctx.drop(Drop("range", f"proposal of slave {k} on {key}"), key)
        elif body.step != self.at[1] or body.episode != self.at[0]:
            if k in self.demotion.demoted:
                self.demotion.heard(body, now)
            ctx.drop(late(ctx, body), key)
        elif k in self.got:
            if self.got[k] == body:
                ctx.drop(Drop("duplicate", f"proposal of slave {k}, answered again"), key)
            else:
                ctx.drop(Drop("stale", f"conflicting or non-member proposal of slave {k}"), key)
        else:  # not a member
            ctx.drop(Drop("stale", f"conflicting or non-member proposal of slave {k}"), key)

    def on_time(self, now: float) -> None:
        if now < self.wake:
            return
        ctx = self.ctx
        if ctx.roster.joins != self._joins:  # a slave rejoined: its silence counts from now
            self._joins, self.began = ctx.roster.joins, now
        if self._have_all():  # only a lost slave is awaited
            self.rejoin.start_again()
            self.deadline = self.wake = now + ctx.resend
            return
        if now < self.deadline:
            ctx.send(ctx.keys.feedback, self.fb)  # resend
            self.rejoin.replay_again(self.got.keys())
            ctx.resent += 1
            if not ctx.resent_steps or ctx.resent_steps[-1] != self.at:
                ctx.resent_steps.append(self.at)
            self.wake = ctx.resend_at(self.deadline, now)
            return
        if not ctx.roster.members:
            raise Abort(ctx.roster.gone("every slave is gone"))
        timeout = ctx.opts.step_timeout
        if self.got and ctx.waits:  # present but silent: wait on, resending
            silent = sorted(self._waiting_for() - self.got.keys())
            waited = now - self.began
            if waited >= ctx.opts.slave_timeout:
                self.rejoin.give_up(silent, waited, now)
                self.wake = now  # judged again at once
                return
            ctx.event(f"slaves {silent} silent for {timeout:g} s at step {self.at[1]}; waiting (--on-slave-loss wait)")
        elif self.got:
            self.finished = True  # skip: on without the silent ones
            return
        elif now - self.began >= ctx.opts.env_timeout:  # nothing at all, for as long as the env may be silent
            ctx.silent(
                now,
                self.began,
                f"no proposal for step {self.at[1]} of episode {self.at[0]} within {now - self.began:.0f} s",
            )
        else:  # nothing at all: the run cannot choose without a proposal, so it waits on
            ctx.event(f"no proposal for step {self.at[1]} within {timeout:g} s; waiting on")
        self.deadline = now + timeout
        self.wake = ctx.resend_at(self.deadline, now)

    def over(self, now: float) -> bool:
        if not self.finished and (self._have < len(self._waiting_for()) or self.rejoin.awaiting(now)):
            return False
        self.rejoin.pending_fb = None
        if not self.got:
            raise Abort(self.ctx.roster.gone("every slave is gone"))
        return True

    def proposals(self) -> list[Proposal]:
        """The answers, in k order; their members' fault records updated."""
        got = self.got
        self.demotion.account(self.at[1], self.ctx.roster.members, got.keys())
        return [got[k] for k in sorted(got)]


class Confirm:
    """An episode's last Feedback asks for no proposal: the members' Acks, resending it
    every --resend-ms, until --step-timeout (as for a proposal)."""

    def __init__(self, ctx: Context, rejoin: Rejoin, demotion: Demotion, fb: Feedback, now: float):
        self.ctx, self.rejoin, self.demotion, self.fb = ctx, rejoin, demotion, fb
        self.acked: set[int] = set()
        self.began = now  # since when the silent are silent (a rejoin starts it again)
        self._joins = ctx.roster.joins
        self.deadline = now + ctx.opts.step_timeout
        self.wake = ctx.resend_at(self.deadline, now)
        self.finished = False
        rejoin.pending_fb = fb

    def on_message(self, key: str, body, now: float) -> None:
        fb = self.fb
        if (
            type(body) is Ack
            and key == self.ctx.prop_keys.get(body.k)
            and (body.episode, body.step) == (fb.episode, fb.step)
        ):
            self.acked.add(body.k)
            self.rejoin.unconfirmed.discard(body.k)

    def on_time(self, now: float) -> None:
        if now < self.wake:
            return
        ctx, fb = self.ctx, self.fb
        if ctx.roster.joins != self._joins:  # a slave rejoined: its silence counts from now
            self._joins, self.began = ctx.roster.joins, now
        if now >= self.deadline:
            missing = sorted(ctx.roster.members - self.demotion.demoted - self.acked)
            ctx.event(
                f"slaves {missing} did not acknowledge the last step {fb.step} of "
                f"episode {fb.episode} within {ctx.opts.step_timeout:g} s"
                + ("; waiting (--on-slave-loss wait)" if ctx.waits else "")
            )
            if not ctx.waits:
                self.finished = True
                return
            if now - self.began >= ctx.opts.slave_timeout:
                self.rejoin.give_up(missing, now - self.began, now)
            self.deadline = now + ctx.opts.step_timeout
        ctx.send(ctx.keys.feedback, fb)  # resend
        self.rejoin.replay_again(self.acked)
        ctx.resent += 1
        self.wake = ctx.resend_at(self.deadline, now)

    def over(self, now: float) -> bool:
        wait_for = self.ctx.roster.members - self.demotion.demoted
        if self.finished or (wait_for <= self.acked and not self.rejoin.awaiting(now)):
            self.rejoin.pending_fb = None
            return True
        return False
