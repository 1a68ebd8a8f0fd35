"""The shapes the roles share without importing each other: what a learner is told of its
world (Spaces), a world (World) and a learner (Learner), as typing protocols."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from dsarsa.common.messages import Feedback, Proposal
from dsarsa.common.wire import Drop


@dataclass(frozen=True)
class Spaces:
    """What a learner is told of its world: the sizes of its Discrete spaces and R_max
    (None: the world declares none), and the first index of each space (Gymnasium's
    Discrete(n, start))."""

    n_states: int
    n_actions: int
    r_max: float | None = None
    obs_start: int = 0
    act_start: int = 0


class World(Protocol):
    """A world as the env core steps it: pure functions of (state, action, rng), with the
    rng the world's own Generator. `action` None is "no action yet" (the hold prefill
    before the first command)."""

    @property
    def name(self) -> str: ...
    @property
    def n_states(self) -> int: ...
    @property
    def n_actions(self) -> int: ...
    @property
    def r_max(self) -> float | None: ...

    def initial(self, rng: np.random.Generator) -> int: ...

    def step(self, state: int, action: int | None, rng: np.random.Generator) -> tuple[int, float, bool, bool]:
        """(next state, reward, terminated, truncated)."""
        ...

    def terminal(self, state: int) -> bool: ...


class Learner(Protocol):
    """One or more slaves (Algorithm 1): each Feedback in, the slaves' Proposals out
    (Algorithm 2, lines 9 and 7); none for an episode's last Feedback."""

    ks: list[int]

    def observe(self, fb: Feedback) -> Sequence[Proposal]: ...


class Out(Protocol):
    """Where a role's messages go (common.transport's Outbox)."""

    def put(self, key: str, payload: bytes) -> None: ...


class Drops(Protocol):
    """How a role counts and logs a dropped message (common.transport's DropLog)."""

    def __call__(self, drop: Drop, key: str) -> None: ...

    @property
    def counts(self) -> dict[str, int]: ...
