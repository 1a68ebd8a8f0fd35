"""Action policies π over rows of Q, vectorised over a stack of slaves (MBS+R-max's; the
dSARSA(λ)k bank selects with slave/kernel.select, which the tests hold equal to this).

Every decision consumes exactly two uniforms from the deciding slave's own stream, so a
slave draws the same numbers whether it runs alone or stacked with others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsarsa.common.config import parse_policy, policy_name


@dataclass(frozen=True)
class Policy:
    """`greedy` (uniformly random tie-breaking), `softmax` (inverse temperature beta) or
    `egreedy` (epsilon-greedy, ties broken at random)."""

    kind: str
    param: float = 0.0

    @classmethod
    def parse(cls, text: str) -> Policy:
        return cls(*parse_policy(text))

    def __str__(self) -> str:
        return policy_name(self.kind, self.param)

    def select(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Choose one action per row of q (shape (K, A)) from uniforms u (shape (K, 2))."""
        u0 = u[:, 0]
        if self.kind == "softmax":
            w = np.exp(self.param * (q - q.max(axis=1, keepdims=True)))
            cum = w.cumsum(axis=1)
            return (cum > (u0 * cum[:, -1])[:, None]).argmax(axis=1)
        ties = q == q.max(axis=1, keepdims=True)
        cum = ties.cumsum(axis=1)
        pick = (u0 * cum[:, -1]).astype(np.int64)  # which of the tied maxima, 0-based
        greedy = (cum > pick[:, None]).argmax(axis=1)
        if self.kind == "egreedy":
            explore = u[:, 1] < self.param
            return np.where(explore, (u0 * q.shape[1]).astype(np.int64), greedy)
        return greedy


class UniformStream:
    """Two uniforms per decision for each of a stack of slaves, drawn in blocks from each
    slave's own Generator (block size does not change the numbers a slave sees)."""

    __slots__ = ("rngs", "block", "_buf", "_pos")

    def __init__(self, rngs: list[np.random.Generator], block: int = 512):
        self.rngs = rngs
        self.block = block
        self._buf = np.empty((len(rngs), block, 2))
        self._pos = block

    def next(self) -> np.ndarray:
        if self._pos == self.block:
            for i, rng in enumerate(self.rngs):
                self._buf[i] = rng.random((self.block, 2))
            self._pos = 0
        u = self._buf[:, self._pos]
        self._pos += 1
        return u
