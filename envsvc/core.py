"""The environment side of a run: a world behind a delay line, with time limits.

Pure and synchronous; the env service process wraps exactly this object.
"""

from __future__ import annotations

import numpy as np

from dsarsa.common.config import DelayDistribution, DelaySchedule
from dsarsa.common.errors import require
from dsarsa.common.messages import NO_ACK, Command, Observation
from dsarsa.common.protocols import World
from dsarsa.envsvc.delayline import DelayLine


class EnvCore:
    """Steps a world through the delay line and measures the delay each action met.

    An episode is truncated at `max_steps` steps, and the run at `budget` steps in all
    (None: no limit). `lags[g]` is the measured delay of the action applied at global step
    g (applied step minus sent step), or -1 where the prefill supplied it.

    With `ack` on, each Observation's ack is the step of the command applied to produce it
    (NO_ACK for the prefill): the command's own step, `origin`, recorded per episode step
    as each command is applied (a real-time env applies the newest command at a later step
    than its own). Off, no origin is recorded and every ack is NO_ACK.
    """

    def __init__(
        self,
        world: World,
        schedule: DelaySchedule | DelayDistribution,
        prefill: str | int,
        world_rng: np.random.Generator,
        delay_rng: np.random.Generator,
        max_steps: int | None = None,
        budget: int | None = None,
        ack: bool = False,
    ):
        require(max_steps is None or max_steps >= 1, f"--max-steps must be >= 1, got {max_steps}")
        require(budget is None or budget >= 1, f"--steps must be >= 1, got {budget}")
        self.world = world
        self.line = DelayLine(schedule, prefill, world.n_actions, delay_rng)
        self.rng = world_rng
        self.max_steps = max_steps
        self.budget = budget
        self.episode = -1
        self.step_index = 0
        self.state = -1
        self.global_step = 0
        self.lags: list[int] = []
        self.ack = ack
        self._origins: list[int] | None = [] if ack else None  # episode step -> its command's step
        self._n_actions = world.n_actions

    @property
    def exhausted(self) -> bool:
        """The run's step budget is spent."""
        return self.budget is not None and self.global_step >= self.budget

    def reset(self, episode: int) -> Observation:
        """Start an episode: s_0 from the world, nothing in flight on the line."""
        self.episode = episode
        self.step_index = 0
        self.line.reset()
        if self._origins is not None:
            self._origins = []
        self.state = self.world.initial(self.rng)
        return Observation(episode, 0, self.state, 0.0, self.world.terminal(self.state), self._truncated())

    def _truncated(self) -> bool:
        return (self.max_steps is not None and self.step_index >= self.max_steps) or self.exhausted

    def valid_action(self, action: int) -> bool:
        return isinstance(action, int) and 0 <= action < self._n_actions

    def step(self, command: Command, origin: int | None = None) -> Observation:
        """Apply the action due now (sent k steps ago, or the prefill); report step n+1.

        `origin` is the step the command was made for (default: command.step, which is n),
        read only with acks on: step n+1's ack is the origin of the command applied now."""
        n, action = self.step_index, command.action
        if command.episode != self.episode or command.step != n:
            raise ValueError(
                f"command for episode {command.episode} step {command.step}, expected episode {self.episode} step {n}"
            )
        if not (isinstance(action, int) and 0 <= action < self._n_actions):
            raise ValueError(f"action must be in [0, {self._n_actions}), got {action!r}")
        origins = self._origins
        if origins is not None:
            origins.append(n if origin is None else origin)
        applied, sent = self.line.send(action, n, self.global_step)
        self.lags.append(-1 if sent is None else n - sent)
        self.state, reward, done, truncated = self.world.step(self.state, applied, self.rng)
        self.step_index = n = n + 1
        self.global_step += 1
        if not truncated:
            truncated = (self.max_steps is not None and n >= self.max_steps) or self.exhausted
        if origins is None:
            return Observation(self.episode, n, self.state, reward, done, (not done) and truncated)
        ack = NO_ACK if sent is None else origins[sent]
        return Observation(self.episode, n, self.state, reward, done, (not done) and truncated, ack)
