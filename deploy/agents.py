"""dsarsa's algorithms for your own loop: `action = agent.act(obs, reward, terminated, truncated)`.

The public import path is `dsarsa.deploy.agents` (`make_agent`, `Agent`, `spaces_of`); the
delay wrapper for a Gymnasium env is `dsarsa.envsvc.wrappers.ActionDelay`.

An Agent is the learner side of `dsarsa run` (the same learners, the same master and the
same Algorithm 2 loop, dsarsa.master.loop) driven by your calls instead of the env core:

    env = ActionDelay(gym.make("CliffWalking-v1"), delay=3)
    agent = make_agent("dsarsa-x", env, kmax=7, seed=0)
    obs, info = env.reset(seed=0)
    for episode in range(100):
        reward, terminated, truncated = 0.0, False, False
        while (action := agent.act(obs, reward, terminated, truncated)) is not None:
            obs, reward, terminated, truncated, info = env.step(action)
        obs, info = env.reset()

act() returns the action to take, or None once it has learned from an episode's last
step (terminated or truncated); the next call starts the next episode, its reward unread.
With the same seed this loop gives the trajectory of `dsarsa run --world gym:ID --seed 0
--runs 1` (tests/test_gym.py proves it). Like the CLI's, the agent never sees the delay.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from dsarsa.common.config import ALGOS, GYM_PREFIX, RunConfig
from dsarsa.common.errors import ConfigError, require
from dsarsa.common.messages import Command, Observation
from dsarsa.common.protocols import Spaces
from dsarsa.common.wire import MAX_REWARD, EpisodeStart
from dsarsa.envsvc.gymworld import declared_r_max
from dsarsa.master.build import build_loop, build_master
from dsarsa.master.loop import Finished
from dsarsa.slave.build import build_learner, check_learners


def _integer(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


#: The RunConfig fields an agent takes (the rest describe the world or the budget).
SETTINGS = (
    "k",
    "kmax",
    "alpha",
    "gamma",
    "lam",
    "policy",
    "confidence_scope",
    "confidence_window",
    "early_predict",
    "terminal_update",
    "rmax_t",
    "rmax_k1",
    "rmax_r",
)


class Agent:
    """One algorithm (sarsa, dsarsa, dsarsa-k, dsarsa-x or mbs-rmax) with its master."""

    def __init__(self, cfg: RunConfig, spaces: Spaces, seed: int):
        self.config, self.spaces, self.seed = cfg, spaces, seed
        check_learners(cfg, spaces)  # R_max for mbs-rmax; the tables' size
        self.learner = build_learner(cfg, spaces, seed)
        self.master = build_master(cfg, seed)
        self._loop = build_loop(replace(cfg, episodes=None, steps=None), self.master)
        self._request: Command | EpisodeStart | Finished = self._loop.start()  # EpisodeStart(0)
        self._step = 0

    @property
    def record(self):
        """The run record: episode returns and lengths, step rewards, predicted delay."""
        return self.master.record

    @property
    def predicted_delay(self) -> int | None:
        """The k of the slave whose action was taken last (dsarsa-x's delay estimate)."""
        return None if self.master.chosen is None else self.master.chosen.k

    def act(self, observation, reward: float = 0.0, terminated: bool = False, truncated: bool = False) -> int | None:
        """Take step n's observation (and r_n, unread at step 0); return a_n, or None when
        the episode has ended (Algorithm 2, lines 7-9, with the learners' Algorithm 1)."""
        sp = self.spaces
        s = int(observation) - sp.obs_start if _integer(observation) else -1
        if not 0 <= s < sp.n_states:
            raise ValueError(
                f"observation {observation!r} is not a state of Discrete({sp.n_states}, start={sp.obs_start})"
            )
        if isinstance(reward, (bool, np.bool_)) or not isinstance(reward, (int, float, np.integer, np.floating)):
            raise ValueError(f"reward must be a real number, got {reward!r}")
        r = float(reward) if self._step else 0.0
        if not (math.isfinite(r) and abs(r) <= MAX_REWARD):
            raise ValueError(f"reward must be finite and within ±{MAX_REWARD:g}, got {reward!r}")
        done = bool(terminated) and self._step > 0
        cut = bool(truncated) and self._step > 0 and not done
        assert not isinstance(self._request, Finished), "an agent's loop has no budget"
        episode = self._request.episode
        fb = self._loop.on_observation(Observation(episode, self._step, s, r, done, cut))
        self._request = self._loop.on_proposals(self.learner.observe(fb))
        if type(self._request) is EpisodeStart:
            self._step = 0
            return None
        assert type(self._request) is Command
        self._step += 1
        return self._request.action + sp.act_start


def spaces_of(env) -> Spaces:
    """The Spaces of a Gymnasium env (or anything with Discrete-like spaces: .n, .start)."""
    obs: Any = getattr(env, "observation_space", None)  # whatever the env has: checked below
    act: Any = getattr(env, "action_space", None)
    try:
        n_s, n_a = obs.n, act.n
        s0: Any = getattr(obs, "start", 0)
        a0: Any = getattr(act, "start", 0)
    except AttributeError:
        n_s = n_a = s0 = a0 = None
    if (
        not all(_integer(x) for x in (n_s, n_a, s0, a0))
        or getattr(obs, "shape", ()) != ()
        or getattr(act, "shape", ()) != ()
    ):
        raise ConfigError(f"make_agent: the env's observation and action spaces must be Discrete, got {obs} and {act}")
    n_s, n_a, s0, a0 = int(n_s), int(n_a), int(s0), int(a0)
    return Spaces(n_s, n_a, declared_r_max(env), s0, a0)


def make_agent(
    algo: str, env=None, *, n_states: int | None = None, n_actions: int | None = None, seed: int = 0, **settings
) -> Agent:
    """An agent for `env` (its Discrete spaces), or for n_states x n_actions.

    `settings` are `dsarsa run`'s learner flags as keywords (kmax, k, alpha, gamma, lam,
    policy, ...). Unset meta-parameters take the generic Gymnasium defaults (see
    dsarsa.common.config.GYM_DEFAULTS). A known-delay algorithm needs k: the agent is not
    told the true delay.
    """
    require(algo in ALGOS, f"algo must be one of {', '.join(ALGOS)}, got {algo!r}")
    unknown = sorted(set(settings) - set(SETTINGS))
    require(not unknown, f"make_agent: unknown settings {unknown} (known: {', '.join(SETTINGS)})")
    if env is not None:
        require(n_states is None and n_actions is None, "make_agent: give env or n_states/n_actions, not both")
        spaces = spaces_of(env)
        spec = getattr(env, "spec", None)
        name = f"{GYM_PREFIX}{spec.id}" if spec is not None else f"{GYM_PREFIX}custom"
    else:
        if n_states is None or n_actions is None:
            raise ConfigError("make_agent: give env, or n_states and n_actions")
        require(
            _integer(n_states) and _integer(n_actions) and n_states >= 1 and n_actions >= 1,
            f"make_agent: n_states and n_actions must be integers >= 1, got {n_states!r}, {n_actions!r}",
        )
        spaces, name = Spaces(int(n_states), int(n_actions)), f"{GYM_PREFIX}custom"
    if algo in ("dsarsa", "dsarsa-k", "mbs-rmax"):
        require(settings.get("k") is not None, f"make_agent: {algo} needs k, the delay it assumes")
    # resolve() wants a delay; the agent is never told one, so its config records its own k.
    cfg = RunConfig(world=name, algo=algo, seed=seed, runs=1, delay=str(settings.get("k") or 0), **settings).resolve()
    return Agent(cfg, spaces, seed)
