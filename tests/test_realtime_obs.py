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
from tests.conftest import NoLink, Outbox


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


def _real_time_env(steps: int):
    """(keys, outbox, env service) on 10 ms ticks, its cliff episode of `steps` begun."""
    from dsarsa.common.link import Latency
    from dsarsa.common.wire import EpisodeStart, Start, encode
    from dsarsa.envsvc.build import world_spaces
    from dsarsa.envsvc.service import EnvService

    cfg = RunConfig(world="cliff", delay="0", algo="dsarsa-k", k=2, steps=steps).resolve()
    keys, out = Keys("t-1"), Outbox()
    env = EnvService(keys, out, NoLink(), 10.0, Latency())
    sp = world_spaces(cfg)
    env.handle(keys.start, encode("t-1", 0, Start(7, cfg.to_dict(), (sp.n_states, sp.n_actions, sp.r_max))))
    env.handle(keys.episode, encode("t-1", 0, EpisodeStart(0)))
    return keys, out, env


def test_a_real_time_env_answers_a_resent_command_with_the_observation_that_followed_it():
    """The master awaits observation 3 (it was lost on the bus) and sends command 2 again:
    the env, which has run on to step 6 holding command 2, sends observation 3 again."""
    from dsarsa.common.wire import decode, encode

    keys, out, env = _real_time_env(100)
    for step in range(3):
        env.handle(keys.cmd, encode("t-1", 0, Command(0, step, 2)))
        env.on_tick(float(step))
    for t in range(3, 6):
        env.on_tick(float(t))  # command 2 held
    sent = [decode(p, "t-1").body for k, p in out.sent if k == keys.obs]
    assert [o.step for o in sent] == list(range(7))
    env.handle(keys.cmd, encode("t-1", 0, Command(0, 2, 2)))  # resent: observation 3 was lost
    again = [decode(p, "t-1").body for k, p in out.sent if k == keys.obs][7:]
    assert again == [sent[3]] and not any(env.drop.counts.values())
    for t in range(6, 100):  # the master catches up to command 97; the budget ends the episode at 100
        if t <= 97:
            env.handle(keys.cmd, encode("t-1", 0, Command(0, t, 1)))
        env.on_tick(float(t))
    assert env.next_tick is None and env._last_obs is not None and env._last_obs.truncated
    env.handle(keys.cmd, encode("t-1", 0, Command(0, 97, 2)))  # the master, behind, lost 98
    last = decode(out.sent[-1][1], "t-1").body
    assert last.step == 98 and not any(env.drop.counts.values())


def test_after_its_episode_ends_a_real_time_env_answers_a_command_it_never_got():
    """The master, far behind the env's clock, lost command 40 and observation 41: when
    it sends command 40 again the episode is over, and the env, which never had command 40,
    sends observation 41 (a tick produced it under command 39)."""
    from dsarsa.common.wire import decode, encode

    keys, out, env = _real_time_env(60)
    for t in range(60):  # commands 0..39 reach it; 40 is lost on the bus
        if t < 40:
            env.handle(keys.cmd, encode("t-1", 0, Command(0, t, 2)))
        env.on_tick(float(t))
    assert env._episode_over()
    sent = {o.step: o for o in (decode(p, "t-1").body for k, p in out.sent if k == keys.obs)}
    before = len(out.sent)
    env.handle(keys.cmd, encode("t-1", 0, Command(0, 40, 1)))  # never arrived the first time
    assert [decode(p, "t-1").body for _, p in out.sent[before:]] == [sent[41]]
    assert not any(env.drop.counts.values())
    env.handle(keys.cmd, encode("t-1", 0, Command(0, 70, 1)))  # no such observation: stale
    assert env.drop.counts == {"stale": 1} and len(out.sent) == before + 1
