"""The control-delay line, kept apart from the world (compare Gymnasium's DelayObservation).

An action sent at step n is applied at step n + k. Until the first command reaches the
world, each episode's applied actions come from the prefill: `hold` (no action: the world
stays put while time and reward run), `random` (seeded) or a fixed action index.

With a random delay (beyond the paper) the link is ordered, as TCP and zenoh are:
command n arrives at step max(n + d_n, the arrival of command n-1), d_n drawn from the
line's Generator; at each step the world applies the newest command that has arrived and
applies it again while nothing newer comes (zero-order hold); a command overtaken on
arrival is never applied; before the first arrival, the prefill. The line draws each
command's delay two commands ahead of its sending, so that a diagnostic can be told the
delays of the commands about to be sent (`arrivals_ahead`) without changing the draws.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from dsarsa.common.config import DelayDistribution, DelaySchedule, parse_prefill


class DelayLine:
    """Holds sent actions until their step comes.

    When the delay shrinks mid-run, a later command due at the same step replaces the
    earlier one (which is never applied); when it grows, the steps nothing was sent for
    take the prefill. (The paper has a constant delay; this is our choice.)
    """

    __slots__ = (
        "schedule",
        "prefill",
        "n_actions",
        "rng",
        "_pending",
        "_constant",
        "_flight",
        "_arrival",
        "_held",
        "_ahead",
    )

    #: random delay: how many commands ahead of the one sent its delay is drawn.
    LOOKAHEAD = 2

    def __init__(
        self,
        schedule: DelaySchedule | DelayDistribution,
        prefill: str | int,
        n_actions: int,
        rng: np.random.Generator,
    ):
        self.schedule = schedule
        self.prefill = parse_prefill(prefill, n_actions)
        self.n_actions = n_actions
        self.rng = rng
        self._pending: dict[int, tuple[int, int]] = {}  # apply step -> (action, sent step)
        constant = isinstance(schedule, DelaySchedule) and len(schedule.entries) == 1
        self._constant = schedule.initial if constant else None  # the paper's one k
        self._flight: deque[tuple[int, int, int]] = deque()  # random delay: (arrival, action, sent step)
        self._arrival = 0  # random delay: the last command's arrival step
        self._held: tuple[int, int] | None = None  # random delay: the command applied last
        self._ahead: deque[int] = deque()  # random delay: the delays of the next commands, drawn

    def reset(self) -> None:
        """A new episode: nothing is in flight."""
        self._pending.clear()
        self._flight.clear()
        self._arrival, self._held = 0, None

    def send(self, action: int, step: int, global_step: int) -> tuple[int | None, int | None]:
        """Take the command sent at `step`; return (action applied at `step`, its sent step).

        The applied action is None for a `hold`; the sent step is None for any prefill.
        """
        k = self._constant
        if k is None:
            schedule = self.schedule
            if isinstance(schedule, DelayDistribution):
                held = self._random(schedule, action, step)
                return held if held is not None else self._prefill()
            k = schedule.at(global_step)
        self._pending[step + k] = (action, step)
        applied = self._pending.pop(step, None)
        if applied is not None:
            return applied
        return self._prefill()

    def _random(self, dist: DelayDistribution, action: int, step: int) -> tuple[int, int] | None:
        """The random delay's rule (the module's docstring): the command applied at `step`."""
        ahead = self._ahead
        while len(ahead) <= self.LOOKAHEAD:
            ahead.append(dist.draw(self.rng))
        self._arrival = max(step + ahead.popleft(), self._arrival)
        flight = self._flight
        flight.append((self._arrival, action, step))
        while flight and flight[0][0] <= step:  # arrived; an older one arriving with it is overtaken
            _, a, sent = flight.popleft()
            self._held = (a, sent)
        return self._held

    def arrivals_ahead(self, step: int) -> dict[int, int]:
        """A diagnostic's view of a random delay before the command of `step` is sent: the
        arrival step of every command still in flight and of the commands of `step` and
        `step` + 1 (what a learner told each command's delay in advance would know)."""
        dist = self.schedule
        assert isinstance(dist, DelayDistribution), "arrivals_ahead: a random delay only"
        ahead = self._ahead
        while len(ahead) < self.LOOKAHEAD:
            ahead.append(dist.draw(self.rng))
        out = {sent: arrival for arrival, _, sent in self._flight}
        out[step] = first = max(step + ahead[0], self._arrival)
        out[step + 1] = max(step + 1 + ahead[1], first)
        return out

    def _prefill(self) -> tuple[int | None, None]:
        if self.prefill == "hold":
            return None, None
        if self.prefill == "random":
            return int(self.rng.integers(self.n_actions)), None
        assert isinstance(self.prefill, int), "parse_prefill: an action index unless hold or random"
        return self.prefill, None
