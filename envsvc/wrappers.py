"""ActionDelay: a Gymnasium wrapper that delays the actions of any env with Discrete spaces.

Gymnasium has DelayObservation (a constant observation delay that fills the first steps
with state 0) but no action delay. This wrapper is the env side of `dsarsa run
--world gym:ID` itself: the same EnvCore, delay line and world, so a loop over
`ActionDelay(gym.make(ID), delay)` with seed s meets exactly the world that run s of
`dsarsa run --world gym:ID --delay ...` meets.

Seeding, as in that run: `reset(seed=s)` starts afresh, as a run of `dsarsa run` does: it
derives the world's Generator and the delay line's from s, and the delay schedule's clock
(the global step of `--delay 5@0,2@1500`) starts again at 0. `reset()` without a seed
goes on: every reset resets the wrapped env with the next seed drawn from the world's
Generator. A first reset without a seed takes fresh OS entropy. So seed the first reset
only, as Gymnasium intends, or a schedule never gets past one episode.
This module needs Gymnasium (the [gym] extra).
"""

from __future__ import annotations

from typing import cast

import gymnasium as gym
import numpy as np

from dsarsa.common.config import DelayDistribution, DelaySchedule, parse_delay, parse_prefill
from dsarsa.common.errors import ConfigError, require
from dsarsa.common.messages import Command
from dsarsa.common.seeding import generator
from dsarsa.envsvc.core import EnvCore
from dsarsa.envsvc.gymworld import GymWorld


class ActionDelay(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """An action sent at step n is applied at step n + k, k from `delay`: an int, or a
    schedule over the wrapper's global step such as "5@0,2@1500" (as `--delay`).

    Before an episode's first action arrives, the env applies the prefill: "random" (the
    default, seeded) or an action index. There is no "hold", since a Gymnasium env has no
    action that stands still. `info` is the wrapped env's, and a step's also carries "lag",
    the delay the applied action met (-1 for a prefill): the true delay is the user's to
    see, not the agent's, which takes only observations and rewards. A step after the
    episode ended raises until reset().
    """

    def __init__(self, env: gym.Env, delay: int | str, prefill: str | int = "random"):
        require(
            not isinstance(delay, bool) and isinstance(delay, (int, str)),
            f"ActionDelay: delay must be an int or a schedule such as '5@0,2@1500', got {delay!r}",
        )
        require(
            not isinstance(prefill, bool), f"ActionDelay: prefill must be random or an action index, got {prefill!r}"
        )
        gym.utils.RecordConstructorArgs.__init__(self, delay=delay, prefill=prefill)
        gym.Wrapper.__init__(self, env)
        spec = getattr(env, "spec", None)
        self._world = GymWorld(env, f"gym:{spec.id}" if spec is not None else type(env.unwrapped).__name__)
        self._schedule = parse_delay(delay)
        self._prefill = parse_prefill(prefill, self._world.n_actions)
        require(
            self._prefill != "hold",
            "ActionDelay: prefill hold needs a stay action, and a "
            "Gymnasium env has none: use random or an action index",
        )
        self._core: EnvCore | None = None
        self._over = False

    @property
    def delay(self) -> DelaySchedule | DelayDistribution:
        return self._schedule

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        require(not options, f"ActionDelay.reset: options are not passed on, got {options!r}")
        require(
            seed is None or (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0),
            f"ActionDelay.reset: seed must be an int >= 0, got {seed!r}",
        )
        if seed is not None or self._core is None:
            # A SeedSequence made without entropy draws fresh OS entropy, an int.
            root = int(cast(int, np.random.SeedSequence().entropy)) if seed is None else int(seed)
            self._core = EnvCore(
                self._world, self._schedule, self._prefill, generator(root, "world"), generator(root, "delay")
            )
        core = self._core
        obs = core.reset(core.episode + 1)
        self._over = False
        return obs.state + self._world.obs_start, dict(self._world.info)

    def step(self, action):
        core = self._core
        if core is None:
            raise ConfigError("ActionDelay.step before reset")
        if self._over:
            raise RuntimeError("ActionDelay.step after the episode ended: call reset() first")
        if isinstance(action, (bool, np.bool_)) or not self.action_space.contains(action):
            raise ValueError(f"ActionDelay.step: action {action!r} is not in {self.action_space}")
        obs = core.step(Command(core.episode, core.step_index, int(action) - self._world.act_start))
        lag = core.lags.pop()  # the wrapper keeps no history of its own
        self._over = obs.done or obs.truncated
        return (
            obs.state + self._world.obs_start,
            obs.reward,
            obs.done,
            obs.truncated,
            {**self._world.info, "lag": lag},
        )
