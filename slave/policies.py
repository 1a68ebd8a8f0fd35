"""Action policies π over rows of Q, vectorised over a stack of slaves.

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

    def select_one(self, q: list[float], u0: float, u1: float) -> int:
        """`select` for one row, on Python floats: the same operations in the same order
        (softmax's exp is numpy's, so that both give the same bits)."""
        if self.kind == "softmax":
            top = max(q)
            beta = self.param
            cum, total = [], 0.0
            for w in np.exp([beta * (x - top) for x in q]).tolist():
                total += w
                cum.append(total)
            cut = u0 * total
            return next((i for i, c in enumerate(cum) if c > cut), 0)
        if self.kind == "egreedy" and u1 < self.param:
            return int(u0 * len(q))
        top = max(q)
        ties = [i for i, x in enumerate(q) if x == top]
        return ties[int(u0 * len(ties))] if ties else 0  # no ties only if q holds nan: select's 0


class UniformStream:
    """Two uniforms per decision for each of a stack of slaves, drawn in blocks from each
    slave's own Generator (block size does not change the numbers a slave sees)."""

    __slots__ = ("rngs", "block", "_buf", "_pos", "_list")

    def __init__(self, rngs: list[np.random.Generator], block: int = 512):
        self.rngs = rngs
        self.block = block
        self._buf = np.empty((len(rngs), block, 2))
        self._pos = block
        self._list: list[list[float]] = []  # next_one's block, as Python floats

    def next(self) -> np.ndarray:
        if self._pos == self.block:
            for i, rng in enumerate(self.rngs):
                self._buf[i] = rng.random((self.block, 2))
            self._pos = 0
        u = self._buf[:, self._pos]
        self._pos += 1
        return u

    def next_one(self) -> tuple[float, float]:
        """next() for a stream of one slave, as Python floats."""
        if self._pos == self.block:
            self._list = self.rngs[0].random((self.block, 2)).tolist()
            self._pos = 0
        u = self._list[self._pos]
        self._pos += 1
        return u[0], u[1]
