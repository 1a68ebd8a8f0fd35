"""The master's side of a run, without I/O: Observation in, Feedback out; Proposals in,
Command out. MasterLoop drives it, in the in-process runner (deploy/compose.run_once) and
in the master service alike."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from dsarsa.common.messages import NO_ACTION, Command, Feedback, Observation, Proposal, Proposals
from dsarsa.master.choice import Master


@dataclass
class RunRecord:
    """What a run produced, as the results file stores it."""

    seed: int
    episode_returns: list[float] = field(default_factory=list)
    episode_lengths: list[int] = field(default_factory=list)
    step_rewards: list[float] = field(default_factory=list)
    predicted_delay: list[int] = field(default_factory=list)


class MasterCore:
    """Algorithm 2's master loop body, one message at a time."""

    def __init__(self, seed: int, rng: np.random.Generator):
        self.choice = Master(rng)
        self.record = RunRecord(seed=seed)
        self._last_action = NO_ACTION
        self._return = 0.0
        self.steps = 0
        self._chosen: Proposal | tuple[Proposals, int] | None = None  # the last decision's proposal

    @property
    def chosen(self) -> Proposal | None:
        """The last decision's proposal (a bank's is built only when asked for)."""
        if type(self._chosen) is tuple:
            batch, i = self._chosen
            self._chosen = batch[i]
        return self._chosen  # type: ignore[return-value]

    def feedback(self, obs: Observation) -> Feedback:
        """Line 9: give all slaves a_n, r_{n+1} and s_{n+1} (and the observation's ack)."""
        if obs.step == 0:
            self._last_action, self._return = NO_ACTION, 0.0
        else:
            self._return += obs.reward
            self.record.step_rewards.append(obs.reward)
        if obs.done or obs.truncated:
            self.record.episode_returns.append(self._return)
            self.record.episode_lengths.append(obs.step)
        return Feedback(
            obs.episode, obs.step, self._last_action, obs.reward, obs.state, obs.done, obs.truncated, obs.ack
        )

    def decide(self, episode: int, step: int, proposals: Sequence[Proposal]) -> Command:
        """Lines 7-8: take the action of the most confident slave; its k is the predicted delay."""
        if type(proposals) is Proposals:  # a bank's lists: no Proposal object unless asked for
            i = self.choice.pick(proposals.confidences)
            k, action = proposals.ks[i], proposals.actions[i]
            self._chosen = (proposals, i)
        else:
            self._chosen = best = self.choice.choose(proposals)
            k, action = best.k, best.action
        self.record.predicted_delay.append(k)
        self._last_action = action
        self.steps += 1
        return Command(episode, step, action)
