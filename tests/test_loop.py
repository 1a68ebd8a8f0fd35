"""Algorithm 2's loop as a state machine (dsarsa.master.loop), driven by hand."""

from __future__ import annotations

import numpy as np
import pytest

from dsarsa.common.config import RunConfig
from dsarsa.common.messages import Command, Observation, Proposal
from dsarsa.common.wire import EpisodeStart
from dsarsa.deploy.compose import run_once
from dsarsa.envsvc.build import build_world
from dsarsa.master.core import MasterCore
from dsarsa.master.loop import Finished, MasterLoop
from dsarsa.slave.build import build_learner


def core() -> MasterCore:
    return MasterCore(0, np.random.default_rng(0))


def test_one_episode_is_reset_feedback_proposals_command_then_the_next_episode():
    seen = []
    loop = MasterLoop(core(), episodes=2, budget=None, observers=[lambda *a: seen.append(a)])
    assert loop.start() == EpisodeStart(0)
    fb = loop.on_observation(Observation(0, 0, 3, 0.0))
    assert (fb.step, fb.action, fb.state) == (0, -1, 3)
    cmd = loop.on_proposals([Proposal(0, 0, 1, 2, 0.5), Proposal(0, 0, 0, 1, 0.9)])
    assert cmd == Command(0, 0, 1)  # line 8: the most confident
    fb = loop.on_observation(Observation(0, 1, 4, -1.0, done=True))
    assert fb.action == 1 and fb.last  # line 9 carries a_{n-1}
    assert loop.on_proposals([]) == EpisodeStart(1)
    assert [s[2].k if s[2] else None for s in seen] == [0, None]
    loop.on_observation(Observation(1, 0, 0, 0.0, truncated=True))
    assert isinstance(loop.on_proposals([]), Finished)


def test_the_step_budget_ends_the_run_mid_episode():
    loop = MasterLoop(core(), episodes=None, budget=2)
    req = loop.start()
    for n in range(2):
        loop.on_observation(Observation(0, n, 0, 0.0))
        req = loop.on_proposals([Proposal(0, n, 0, 0, 0.0)])
        assert req == Command(0, n, 0)
    loop.on_observation(Observation(0, 2, 0, 0.0, truncated=True))  # the env truncates at the budget
    assert isinstance(loop.on_proposals([]), Finished)


def test_misuse_of_the_loop_is_an_error_not_a_silent_step():
    loop = MasterLoop(core(), episodes=1, budget=None)
    with pytest.raises(RuntimeError, match="proposals before an observation"):
        loop.on_proposals([])
    loop.start()
    with pytest.raises(RuntimeError, match="started already"):
        loop.start()
    loop.on_observation(Observation(0, 0, 0, 0.0))
    with pytest.raises(RuntimeError, match="before the proposals"):
        loop.on_observation(Observation(0, 1, 0, 0.0))


def test_driving_the_loop_by_hand_equals_run_once():
    """A third driver, written here, gives run_once's record: the loop is the code path."""
    cfg = RunConfig(world="wmaze", algo="dsarsa-x", kmax=6, episodes=3, runs=1).resolve()
    from dsarsa.envsvc.build import build_env
    from dsarsa.master.build import build_master

    env, master = build_env(cfg, 0), build_master(cfg, 0)
    bank = build_learner(cfg, build_world(cfg), 0)
    slaves = [build_learner(cfg, env.world, 0, [k]) for k in cfg.slave_ks]  # one per k
    loop = MasterLoop(master, cfg.episodes, cfg.steps)
    req = loop.start()
    while not isinstance(req, Finished):
        obs = env.reset(req.episode) if isinstance(req, EpisodeStart) else env.step(req)
        fb = loop.on_observation(obs)
        props = [p for s in slaves for p in s.observe(fb)]
        assert props == bank.observe(fb)  # stacked and separate slaves agree
        req = loop.on_proposals(props)
    ref = run_once(cfg, 0).record
    assert master.record == ref and len(ref.episode_lengths) == 3
