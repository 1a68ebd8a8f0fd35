"""The control-delay line, kept apart from the world (compare Gymnasium's DelayObservation).

An action sent at step n is applied at step n + k. Until the first command reaches the
world, each episode's applied actions come from the prefill: `hold` (no action: the world
stays put while time and reward run), `random` (seeded) or a fixed action index.
"""

from __future__ import annotations

import numpy as np

from dsarsa.common.config import DelaySchedule, parse_prefill


class DelayLine:
    """Holds sent actions until their step comes.

    When the delay shrinks mid-run, a later command due at the same step replaces the
    earlier one (which is never applied); when it grows, the steps nothing was sent for
    take the prefill. (The paper has a constant delay; this is our choice.)
    """

    __slots__ = ("schedule", "prefill", "n_actions", "rng", "_pending", "_constant")

    def __init__(self, schedule: DelaySchedule, prefill: str | int, n_actions: int, rng: np.random.Generator):
        self.schedule = schedule
        self.prefill = parse_prefill(prefill, n_actions)
        self.n_actions = n_actions
        self.rng = rng
        self._pending: dict[int, tuple[int, int]] = {}  # apply step -> (action, sent step)
        self._constant = schedule.entries[0][1] if len(schedule.entries) == 1 else None  # the paper's one k

    def reset(self) -> None:
        """A new episode: nothing is in flight."""
        self._pending.clear()

    def send(self, action: int, step: int, global_step: int) -> tuple[int | None, int | None]:
        """Take the command sent at `step`; return (action applied at `step`, its sent step).

        The applied action is None for a `hold`; the sent step is None for any prefill.
        """
        k = self._constant if self._constant is not None else self.schedule.at(global_step)
        self._pending[step + k] = (action, step)
        applied = self._pending.pop(step, None)
        if applied is not None:
            return applied
        if self.prefill == "hold":
            return None, None
        if self.prefill == "random":
            return int(self.rng.integers(self.n_actions)), None
        assert isinstance(self.prefill, int), "parse_prefill: an action index unless hold or random"
        return self.prefill, None
