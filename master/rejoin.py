"""Rejoin: a role that comes back mid-run is rebuilt by replaying the run to it.

A slave is sent the run's Feedback so far (the journal's, then the one awaiting answers);
the env is sent the run's requests so far. Either may lose its replay on the bus, so a
replay is sent again, whole, until the role's first answer. Under --on-slave-loss wait a
lost slave holds the step until it rejoins or --rejoin-timeout ends.
"""

from __future__ import annotations

from collections.abc import Callable

from dsarsa.common.errors import ConfigError
from dsarsa.common.messages import Feedback
from dsarsa.common.wire import REPLAY_PART, EnvReplay, Replay
from dsarsa.master.context import Abort, Context
from dsarsa.master.faults import Demotion

#: streams(run) -> (the run's journaled Feedback, its requests to the env)
Streams = Callable[[int], tuple[list, list]]


class Rejoin:
    def __init__(self, ctx: Context, streams: Streams | None, journal_size: Callable[[], int]):
        self.ctx = ctx
        self._read = streams
        self._size = journal_size
        self._cache: tuple[tuple[int, int], list, list] | None = None  # ((run, size), feedback, requests)
        self.unconfirmed: set[int] = set()  # slaves sent a Replay, their answer not yet in
        self.env_unconfirmed = False  # sent an EnvReplay, its answer not yet in
        self.pending_fb: Feedback | None = None  # the Feedback awaiting answers (not yet journaled)
        self.demotion: Demotion | None = None  # the run's

    def streams(self) -> tuple[list, list]:
        """This run's journaled Feedback and requests (read once per journal size: a
        role's resends within one step reuse them)."""
        if self._read is None:
            raise ConfigError("no journal to replay from")
        at = (self.ctx.run, self._size())
        if self._cache is None or self._cache[0] != at:
            self._cache = (at, *self._read(self.ctx.run))
        return self._cache[1], self._cache[2]

    def replay_to(self, k: int, again: bool = False) -> None:
        """Slave k built its learner for this run: send it the run's Feedback so far, and
        take it back among the members."""
        ctx = self.ctx
        ctx.roster.rejoining.discard(k)
        try:
            stream = list(self.streams()[0])
        except ConfigError as exc:
            ctx.event(f"slave {k} cannot rejoin: {exc}")
            return
        if self.pending_fb is not None:
            stream.append(self.pending_fb)
        if stream and self.pending_fb is None:  # between steps: its answer is an echo
            ctx.resent_steps.append((stream[-1].episode, stream[-1].step))
        for i in range(0, len(stream), REPLAY_PART):
            part = stream[i : i + REPLAY_PART]
            ctx.send(ctx.keys.replay(k), Replay(k, i, i + len(part) == len(stream), part))
        if stream:
            self.unconfirmed.add(k)
        ctx.roster.lost.pop(k, None)
        ctx.roster.members.add(k)
        if not again:
            ctx.roster.joins += 1
        if self.demotion is not None:
            self.demotion.joined(k)
        if not again:
            ctx.event(f"slave {k} rejoined: replayed {len(stream)} feedback(s) from the journal")

    def replay_again(self, answered) -> None:
        """A resend tick: a rejoined slave that has not answered may have lost its Replay
        (publishers drop under congestion), so it is sent again, whole (idempotent: a
        Replay from entry 0 starts a fresh learner)."""
        self.start_again()
        for k in sorted(self.unconfirmed - set(answered)):
            if k in self.ctx.roster.members:
                self.replay_to(k, again=True)

    def start_again(self) -> None:
        """A resend tick: a present slave that was sent Start mid-run and has not answered
        may have lost the Start or its Ready (a router restarted under them), so Start is
        sent again (the roles that have it answer from their cache)."""
        roster = self.ctx.roster
        if any(("slave", k) in roster.present for k in roster.rejoining):
            self.ctx.send_start()

    def replay_env(self, again: bool = False) -> None:
        """The env built its core for this run: send it the run's requests so far, which
        it applies in order and answers at the last (the one now awaited, if any)."""
        ctx = self.ctx
        ctx.roster.env_rejoining, ctx.roster.env_lost = False, None
        try:
            requests = self.streams()[1]
        except ConfigError as exc:
            raise Abort(f"the env service cannot rejoin: {exc}") from None
        for i in range(0, len(requests), REPLAY_PART):
            part = requests[i : i + REPLAY_PART]
            ctx.send(ctx.keys.env_replay, EnvReplay(i, i + len(part) == len(requests), part))
        self.env_unconfirmed = bool(requests)
        if not again:
            ctx.event(f"env service rejoined: replayed {len(requests)} request(s) from the journal")

    def give_up(self, ks, waited: float, now: float) -> None:
        """Under wait, present slaves silent for --slave-timeout (stopped, or not reading):
        taken out of the step as lost, and named on stdout for dsarsa up, which kills and
        restarts them, so that they rejoin from the journal."""
        ctx = self.ctx
        journal = ctx.opts.journal is not None
        for k in ks:
            ctx.roster.members.discard(k)
            if journal:
                ctx.roster.lost[k] = now
            ctx.event(
                f"slave {k} silent for {waited:.0f} s (--slave-timeout): taken out; "
                + ("waiting for it to rejoin" if journal else "going on without it")
            )
            ctx.say(f"restart slave {k}")

    def awaiting(self, now: float) -> bool:
        """Under wait, lost slaves hold the step until they rejoin or --rejoin-timeout ends."""
        ctx = self.ctx
        roster = ctx.roster
        if not (ctx.waits and (roster.lost or roster.rejoining)):
            return False
        timeout = ctx.opts.rejoin_timeout
        for k, since in sorted(roster.lost.items()):
            if now - since >= timeout:
                del roster.lost[k]
                roster.rejoining.discard(k)
                ctx.event(
                    f"slave {k} did not rejoin within {timeout:g} s; going on with {len(roster.members)} slave(s)"
                )
        return bool(roster.lost)
