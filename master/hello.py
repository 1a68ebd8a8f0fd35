"""Waiting for the roles: their liveliness tokens, then each run's Start/Ready hello.

Each part of the master protocol is a phase: it takes messages and the time, says when it
next needs the time (`wake`), and whether it is over (`over`).
"""

from __future__ import annotations

from dsarsa.common.wire import Drop, Ready
from dsarsa.master.context import ENV, Abort, Context

START_EVERY = 1.0
"""Seconds between the Starts of a run's hello (a Start is answered from a role's cache)."""


class WaitPresent:
    """Until the env's and every slave's tokens are present, for --ready-timeout."""

    def __init__(self, ctx: Context, now: float):
        self.ctx = ctx
        self.need = {ENV} | {("slave", k) for k in ctx.ks}
        self.wake = now + ctx.opts.ready_timeout

    def on_message(self, key: str, body, now: float) -> None:
        pass

    def on_time(self, now: float) -> None:
        if now >= self.wake:
            missing = sorted(f"{r}{'' if r == 'env' else ' ' + str(k)}" for r, k in self.need - self.ctx.roster.present)
            raise Abort(f"not present after {self.ctx.opts.ready_timeout:g} s: {', '.join(missing)}")

    def over(self, now: float) -> bool:
        return self.need <= self.ctx.roster.present


class Hello:
    """Run `run`'s Start, sent every START_EVERY s until the env and every present slave
    answer Ready, for --ready-timeout; then the run's members are the slaves that did."""

    def __init__(self, ctx: Context, seed: int, now: float):
        self.ctx = ctx
        self.start = ctx.start_message(seed)
        self.want = {ENV} | {("slave", k) for k in ctx.ks if ("slave", k) in ctx.roster.present}
        self.ready: set[tuple[str, int]] = set()
        self.deadline = now + ctx.opts.ready_timeout
        self.done = False
        self._send(now)

    def _send(self, now: float) -> None:
        self.ctx.send(self.ctx.keys.start, self.start)
        self.wake = min(self.deadline, now + START_EVERY)

    def on_message(self, key: str, body, now: float) -> None:
        if isinstance(body, Ready):
            keys = self.ctx.keys
            if key != keys.ready("env" if body.role == "env" else f"slave/{body.k}"):
                self.ctx.drop(Drop("range", f"Ready from {body.role} {body.k} on {key}"), key)
            else:
                self.ready.add((body.role, body.k if body.role == "slave" else 0))

    def on_time(self, now: float) -> None:
        if now >= self.deadline:
            self.done = True
        else:
            self._send(now)

    def over(self, now: float) -> bool:
        self.want &= self.ctx.roster.present | {ENV}  # a slave that left is not waited for
        if not (self.done or self.want <= self.ready):
            return False
        ctx = self.ctx
        if ENV not in self.ready:
            raise Abort(f"the env service did not answer Start within {ctx.opts.ready_timeout:g} s")
        ctx.roster.members = {k for r, k in self.ready if r == "slave"}
        if not ctx.roster.members:
            raise Abort("no slave answered Start")
        missing = sorted(set(ctx.ks) - ctx.roster.members)
        if missing:
            ctx.event(f"slaves {missing} not ready; run {ctx.run} goes on without them")
        return True
