"""The control-delay line, kept apart from the world (compare Gymnasium's DelayObservation).

An action sent at step n is applied at step n + k. Until the first command reaches the
world, each episode's applied actions come from the prefill: `hold` (no action: the world
stays put while time and reward run), `random` (seeded) or a fixed action index.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from dsarsa.common.errors import ConfigError, require


MAX_ENTRIES = 1000
_NUMBER = re.compile(r"-?[0-9]{1,12}")   # ASCII digits only: str.isdigit() also takes '²'


@dataclass(frozen=True)
class DelaySchedule:
    """Delay k as a function of the run's global step: `5`, or `5@0,2@1500` (k=5 from step
    0, k=2 from global step 1500 on)."""

    entries: tuple[tuple[int, int], ...]  # (first global step, k), sorted, first at 0

    @classmethod
    def parse(cls, text: str | int) -> "DelaySchedule":
        if isinstance(text, int):
            require(text >= 0, f"--delay must be >= 0, got {text}")
            return cls(((0, text),))
        text = str(text)
        shown = text if len(text) <= 80 else text[:77] + "..."
        parts = text.split(",")
        require(len(parts) <= MAX_ENTRIES, f"--delay takes at most {MAX_ENTRIES} entries, got {len(parts)}")
        entries = []
        for part in parts:
            k_text, _, at_text = part.strip().partition("@")
            if not (_NUMBER.fullmatch(k_text) and (not at_text or _NUMBER.fullmatch(at_text))):
                raise ConfigError(f"--delay must be K or K@STEP,K@STEP,..., got {shown!r}")
            k, at = int(k_text), int(at_text or 0)
            require(k >= 0, f"--delay must be >= 0, got {k}")
            require(at >= 0, f"--delay step must be >= 0, got {at} in {shown!r}")
            entries.append((at, k))
        steps = [at for at, _ in entries]
        require(steps == sorted(set(steps)),
                f"--delay steps must be strictly increasing, got {shown!r}")
        require(steps[0] == 0, f"--delay must start at step 0, got {shown!r}")
        return cls(tuple(entries))

    def at(self, global_step: int) -> int:
        if len(self.entries) == 1:
            return self.entries[0][1]
        k = self.entries[0][1]
        for first, kk in self.entries:
            if global_step >= first:
                k = kk
        return k

    @property
    def initial(self) -> int:
        return self.entries[0][1]

    @property
    def max_delay(self) -> int:
        return max(k for _, k in self.entries)

    def __str__(self) -> str:
        if len(self.entries) == 1:
            return str(self.entries[0][1])
        return ",".join(f"{k}@{at}" for at, k in self.entries)


def parse_prefill(text: str | int, n_actions: int | None = None) -> str | int:
    """`hold`, `random`, or an action index."""
    if isinstance(text, int) or _NUMBER.fullmatch(str(text)):
        index = int(text)
        limit = f" < {n_actions}" if n_actions is not None else ""
        require(index >= 0 and (n_actions is None or index < n_actions),
                f"--prefill action index must be >= 0{limit}, got {index}")
        return index
    require(text in ("hold", "random"),
            f"--prefill must be hold, random or an action index, got {str(text)[:40]!r}")
    return str(text)


class DelayLine:
    """Holds sent actions until their step comes.

    When the delay shrinks mid-run, a later command due at the same step replaces the
    earlier one (which is never applied); when it grows, the steps nothing was sent for
    take the prefill. (The paper has a constant delay; this is our choice.)
    """

    __slots__ = ("schedule", "prefill", "n_actions", "rng", "_pending")

    def __init__(self, schedule: DelaySchedule, prefill: str | int, n_actions: int,
                 rng: np.random.Generator):
        self.schedule = schedule
        self.prefill = parse_prefill(prefill, n_actions)
        self.n_actions = n_actions
        self.rng = rng
        self._pending: dict[int, tuple[int, int]] = {}  # apply step -> (action, sent step)

    def reset(self) -> None:
        """A new episode: nothing is in flight."""
        self._pending.clear()

    def send(self, action: int, step: int, global_step: int) -> tuple[int | None, int | None]:
        """Take the command sent at `step`; return (action applied at `step`, its sent step).

        The applied action is None for a `hold`; the sent step is None for any prefill.
        """
        k = self.schedule.at(global_step)
        self._pending[step + k] = (action, step)
        applied = self._pending.pop(step, None)
        if applied is not None:
            return applied
        if self.prefill == "hold":
            return None, None
        if self.prefill == "random":
            return int(self.rng.integers(self.n_actions)), None
        return self.prefill, None
