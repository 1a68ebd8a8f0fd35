"""The per-step messages of Algorithm 2, shared by the in-process runner and the service.

One step n of an episode, as the in-process runner (deploy/compose.run_once) and the Zenoh
service both run it:

    env    -> master : Observation(n, s_n, r_n, done, truncated)
    master -> slaves : Feedback(n, a_{n-1}, r_n, s_n, done, truncated)   (Alg. 2 line 9)
    slaves -> master : Proposal(n, k, proposed action, confidence)       (Alg. 2 line 7)
    master -> env    : Command(n, a_n)                                   (Alg. 2 line 8)

Step 0 of an episode carries no action (NO_ACTION) and reward 0. Nothing here tells a
learner the true delay: the env service keeps its measured lags to itself.

Messages are slotted dataclasses, treated as immutable values. They are not frozen: a
frozen dataclass costs four times as much to build, and every step builds kmax+2 of them.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import overload

NO_ACTION = -1
NO_ACK = -1
"""An Observation's ack when no command produced it (the prefill), or acks are off."""


@dataclass(slots=True)
class Observation:
    """What the env service reports after applying the action due at step n-1; with
    acks on (`--ack`), `ack` is the step of the command applied at step n-1."""

    episode: int
    step: int
    state: int
    reward: float
    done: bool = False
    truncated: bool = False
    ack: int = NO_ACK


@dataclass(slots=True)
class Feedback:
    """What every slave receives: the executed a_{n-1} and the observation of step n
    (with its ack, when acks are on)."""

    episode: int
    step: int
    action: int
    reward: float
    state: int
    done: bool = False
    truncated: bool = False
    ack: int = NO_ACK

    @property
    def last(self) -> bool:
        return self.done or self.truncated


@dataclass(slots=True)
class Proposal:
    """A slave's answer at step n: the action it proposes and its confidence t/T."""

    episode: int
    step: int
    k: int
    action: int
    confidence: float


@dataclass(slots=True)
class Command:
    """The action the master executes at step n."""

    episode: int
    step: int
    action: int


class Proposals(Sequence[Proposal]):
    """One step's proposals of a bank of slaves, as parallel lists (no object per slave):
    a Sequence of Proposal to whoever reads it as one, and its lists to the master's
    choice. `ks` is strictly increasing."""

    __slots__ = ("episode", "step", "ks", "actions", "confidences")

    def __init__(self, episode: int, step: int, ks: Sequence[int], actions: list[int], confidences: list[float]):
        self.episode, self.step, self.ks, self.actions, self.confidences = episode, step, ks, actions, confidences

    def __len__(self) -> int:
        return len(self.ks)

    @overload
    def __getitem__(self, i: int) -> Proposal: ...
    @overload
    def __getitem__(self, i: slice) -> list[Proposal]: ...
    def __getitem__(self, i: int | slice) -> Proposal | list[Proposal]:
        if isinstance(i, slice):
            return [self[j] for j in range(len(self.ks))[i]]
        return Proposal(self.episode, self.step, self.ks[i], self.actions[i], self.confidences[i])

    def __iter__(self) -> Iterator[Proposal]:
        ep, step = self.episode, self.step
        for k, a, c in zip(self.ks, self.actions, self.confidences):
            yield Proposal(ep, step, k, a, c)

    def __repr__(self) -> str:
        return f"Proposals({list(self)!r})"

    def __eq__(self, other: object) -> bool:
        if isinstance(other, Sequence):
            return list(self) == list(other)
        return NotImplemented
