"""The master's choice (Algorithm 2, line 8): the proposal of the most confident slave."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dsarsa.common.messages import Proposal, Proposals


class Master:
    """Picks the proposal with the highest confidence; ties are broken uniformly at random
    from the master's own Generator. The chosen slave's k is the predicted delay."""

    __slots__ = ("rng",)

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def choose(self, proposals: Sequence[Proposal]) -> Proposal:
        if type(proposals) is not Proposals:  # a bank's are in order of k already
            # Ties are taken in order of k, so the draw does not depend on arrival order.
            proposals = sorted(proposals, key=lambda p: p.k)
            return proposals[self.pick([p.confidence for p in proposals])]
        return proposals[self.pick(proposals.confidences)]

    def pick(self, confidences: list[float]) -> int:
        """`choose` on confidences in order of k: the index of the chosen one (a draw only
        when the best is tied)."""
        if not confidences:
            raise ValueError("no proposal to choose from")
        best = max(confidences)
        if confidences.count(best) == 1:
            return confidences.index(best)
        tied = [i for i, c in enumerate(confidences) if c == best]
        return tied[int(self.rng.integers(len(tied)))]
