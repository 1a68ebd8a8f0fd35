"""Algorithm 2's loop, written once, as a sans-I/O state machine (h11's model).

The loop never does I/O: its driver asks it what to send, performs that, and feeds the
answer back. Each step is one exchange of each kind:

    request = loop.start()                        # EpisodeStart(0), or Finished
    while not isinstance(request, Finished):
        obs = <the env's answer to request>       # EpisodeStart -> reset, Command -> step
        fb = loop.on_observation(obs)             # line 9: send fb to every slave
        request = loop.on_proposals(<their answers to fb>)    # lines 7-8 ([] on the last fb)

The in-process runner (`dsarsa.deploy.compose.run_once`) answers with direct calls; the
master service answers with messages on the bus. Observers watch every step there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import final

from dsarsa.common.messages import Command, Feedback, Observation, Proposal
from dsarsa.common.wire import EpisodeStart
from dsarsa.master.core import MasterCore

#: observer(fb, proposals, chosen): once per Feedback, after the decision; at an episode's
#: last Feedback proposals is [] and chosen is None.
Observer = Callable[[Feedback, Sequence[Proposal], "Proposal | None"], None]


@final
@dataclass(frozen=True, slots=True)
class Finished:
    """The run's budget (episodes or steps) is spent."""


class MasterLoop:
    """Whole episodes until `episodes` are done or `budget` steps are decided."""

    def __init__(self, core: MasterCore, episodes: int | None, budget: int | None, observers: Sequence[Observer] = ()):
        self.core = core
        self.episodes, self.budget = episodes, budget
        self.observers = tuple(observers)
        self.episode = -1
        self._fb: Feedback | None = None  # the Feedback awaiting its proposals

    @property
    def exhausted(self) -> bool:
        return self.budget is not None and self.core.steps >= self.budget

    def _next_episode(self) -> EpisodeStart | Finished:
        self.episode += 1
        if (self.episodes is not None and self.episode >= self.episodes) or self.exhausted:
            return Finished()
        return EpisodeStart(self.episode)  # line 5: the env resets

    def start(self) -> EpisodeStart | Finished:
        if self.episode != -1:
            raise RuntimeError("the loop has started already")
        return self._next_episode()

    def on_observation(self, obs: Observation) -> Feedback:
        """Line 9: the Feedback for every slave."""
        if self._fb is not None:
            raise RuntimeError("an observation before the proposals of the last feedback")
        self._fb = fb = self.core.feedback(obs)
        return fb

    def on_proposals(self, proposals: Sequence[Proposal]) -> Command | EpisodeStart | Finished:
        """Lines 7-8: the chosen action; after an episode's last Feedback (no proposals),
        the next episode."""
        fb, self._fb = self._fb, None
        if fb is None:
            raise RuntimeError("proposals before an observation")
        if fb.last:
            for watch in self.observers:
                watch(fb, (), None)
            return self._next_episode()
        command = self.core.decide(fb.episode, fb.step, proposals)
        for watch in self.observers:
            watch(fb, proposals, self.core.chosen)
        return command
