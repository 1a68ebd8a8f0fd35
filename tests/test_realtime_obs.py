"""The master in real time (--tick-ms): the env runs ahead of it, so an observation may
come before the master waits for it, even while it waits for the one before (a jittered
link reorders them). Every observation newer than the one awaited is kept for its step;
only older ones are dropped."""

from __future__ import annotations

from collections import deque
from types import SimpleNamespace

from dsarsa.common.config import RunConfig
from dsarsa.common.messages import Command, Observation
from dsarsa.common.protocols import Spaces
from dsarsa.common.wire import Keys
from dsarsa.master.context import ENV, Context
from dsarsa.master.exchange import ObsWait
from dsarsa.master.options import MasterOptions


class Drops:
    def __init__(self):
        self.seen: list[tuple[str, str]] = []

    def __call__(self, drop, key):
        self.seen.append((drop.reason, drop.detail))

    @property
    def counts(self):
        return {}


def context() -> tuple[Context, Drops]:
    cfg = RunConfig(world="cliff", algo="dsarsa-k", k=2, steps=100).resolve()
    drops = Drops()
    ctx = Context(cfg, Spaces(10, 3, 10.0), Keys("t-1"), MasterOptions(out="unused.json"), drops)
    ctx.roster.present.add(ENV)
    return ctx, drops


def wait_for(ctx: Context, early: deque, step: int) -> ObsWait:
    """The wait for the observation answering the command of `step`."""
    fake = SimpleNamespace(env_unconfirmed=False, demoted=set())
    return ObsWait(ctx, fake, fake, early, Command(0, step, 1), 0.0)


def obs(step: int) -> Observation:
    return Observation(0, step, step % 10, 1.0)


def test_an_observation_that_overtakes_the_awaited_one_waits_for_its_own_step():
    ctx, drops = context()
    early: deque = deque()
    w = wait_for(ctx, early, 4)  # awaits observation 5
    w.on_message(ctx.keys.obs, obs(6), 0.01)  # 6 came first (the link reordered them)
    w.on_message(ctx.keys.obs, obs(5), 0.02)
    assert w.over(0.02) and w.obs == obs(5) and drops.seen == []
    w.on_message(ctx.keys.obs, obs(7), 0.03)  # the same batch: it came after 5, before the next wait
    nxt = wait_for(ctx, early, 5)  # awaits 6: it is there, and 7 stays for its own step
    assert nxt.over(0.03) and nxt.obs == obs(6) and list(early) == [obs(7)]
    assert wait_for(ctx, early, 6).obs == obs(7) and not early and drops.seen == []


def test_an_observation_older_than_the_awaited_one_is_dropped_as_a_duplicate():
    ctx, drops = context()
    early: deque = deque([obs(3), obs(9)])
    w = wait_for(ctx, early, 4)
    assert drops.seen == [("stale", "observation 0/3, expected (0, 5)")] and list(early) == [obs(9)]
    w.on_message(ctx.keys.obs, obs(4), 0.01)
    assert drops.seen[-1] == ("duplicate", "observation 0/4, expected 0/5") and w.obs is None
