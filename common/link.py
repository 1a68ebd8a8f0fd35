"""An artificial slow link, without I/O: --link-latency-ms D[:J] and the receiving end
that releases each item D ± J ms after it arrived (the caller passes the clock in)."""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from dsarsa.common.errors import ConfigError, require

MAX_LATENCY_MS = 60_000.0
"""A minute: a longer hold is a mistake, not a link (and inf or nan never ends)."""
MAX_TICK_MS = 60_000.0
"""Real-time mode's step period, at most a minute (inf or nan would never tick)."""


@dataclass(frozen=True)
class Latency:
    """--link-latency-ms D[:J]: hold each message D ms, ± J ms uniform jitter."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0

    @classmethod
    def parse(cls, text: str | None) -> Latency:
        if not text:
            return cls()
        d, _, j = str(text).partition(":")
        try:
            out = cls(float(d), float(j) if j else 0.0)
        except ValueError:
            raise ConfigError(f"--link-latency-ms must be D or D:J in ms, got {text!r}") from None
        require(
            0 <= out.delay_ms <= MAX_LATENCY_MS and 0 <= out.jitter_ms <= out.delay_ms,
            f"--link-latency-ms needs 0 <= D <= {MAX_LATENCY_MS:g} and 0 <= J <= D, got {text!r}",
        )
        return out

    def __str__(self) -> str:
        return f"{self.delay_ms:g}:{self.jitter_ms:g}"

    @property
    def active(self) -> bool:
        return self.delay_ms > 0


class DelayedIntake:
    """The receiving end of a slow link: items come out D ± J ms after they went in, in
    order (a later item never overtakes an earlier one). Jitter is drawn from `rng`."""

    def __init__(self, latency: Latency, rng: np.random.Generator):
        self.latency = latency
        self.rng = rng
        self._held: collections.deque = collections.deque()
        self._last = 0.0

    def push(self, item, now: float) -> None:
        lat = self.latency
        d = lat.delay_ms + (self.rng.uniform(-lat.jitter_ms, lat.jitter_ms) if lat.jitter_ms else 0.0)
        self._last = max(self._last, now + d / 1000.0)
        self._held.append((self._last, item))

    def next_release(self) -> float | None:
        return self._held[0][0] if self._held else None

    def pop(self, now: float):
        """The oldest item whose time has come, or None."""
        if self._held and self._held[0][0] <= now:
            return self._held.popleft()[1]
        return None
