"""Demotion: which slaves the master does not wait for, and each slave's fault record.

A slave that misses --demote-after step deadlines in a row is demoted: the master stops
waiting for it. A demoted slave that answers any step within the deadline of that step's
feedback is waited for again from the next step on. No I/O and no clock of its own: the
caller passes the time.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from dsarsa.common.messages import Proposal
from dsarsa.master.core import MasterCore

MAX_SPANS = 32
"""Demotion spans kept per slave (the most recent; older ones are only counted)."""
MAX_LEAD = 500
"""Steps a demoted slave may fall behind before the master waits for it again. zenoh's
queues toward a reader that stopped fill after some thousands of messages and then block
the router for everyone; past this lead a stopped slave costs deadlines, as it did before
demotion, until its lease ends and it is lost."""


class SlaveFaults:
    """One slave's fault record, bounded: counts, and the spans of the steps (global step
    indices, first and last) at which the master did not wait for it."""

    __slots__ = ("missed", "in_a_row", "spans", "older_spans", "heard", "stalled")

    def __init__(self):
        self.missed = 0  # deadlines missed in all
        self.in_a_row = 0  # deadlines missed since its last answer in time
        self.spans: deque[list[int]] = deque(maxlen=MAX_SPANS)  # [first, last]; last -1: open
        self.older_spans = 0
        self.heard = 0  # the master's step when it last heard from it (demoted)
        self.stalled = False  # too far behind: waited for, not demoted again until it answers

    @property
    def demoted(self) -> bool:
        return bool(self.spans) and self.spans[-1][1] < 0

    def demote(self, after: int) -> None:
        """Not waited for from the step after `after`."""
        if len(self.spans) == MAX_SPANS:
            self.older_spans += 1
        self.spans.append([after + 1, -1])
        self.heard = after

    def restore(self, last: int) -> None:
        """Waited for again after step `last`, the last one it was not waited for."""
        self.spans[-1][1] = last

    def as_json(self) -> dict:
        return {"missed": self.missed, "demoted_spans": [list(s) for s in self.spans], "older_spans": self.older_spans}


class Demotion:
    """Every slave's fault record in one run (whose core is `core`), and the set not
    waited for."""

    def __init__(self, ks, core: MasterCore, step_timeout: float, demote_after: int, event: Callable[[str], None]):
        self.core = core
        self.step_timeout, self.demote_after, self.event = step_timeout, demote_after, event
        self.faults: dict[int, SlaveFaults] = {k: SlaveFaults() for k in ks}
        self.demoted: set[int] = set()  # members not waited for
        self.behind: set[int] = set()  # members that missed the last deadline
        self.back: set[int] = set()  # demoted members that answered in time
        self.sent: dict[tuple[int, int], float] = {}  # feedback send times, while some are demoted

    def sent_feedback(self, episode: int, step: int, now: float) -> None:
        """A Feedback went out: its time is kept while some slave is demoted, to judge
        that slave's answer."""
        if self.demoted:
            sent = self.sent
            sent[(episode, step)] = now
            if len(sent) > MAX_LEAD:
                del sent[next(iter(sent))]

    def heard(self, p: Proposal, now: float) -> None:
        """A demoted slave's proposal, for any step: it is back if it came within the
        deadline of that step's feedback."""
        self.faults[p.k].heard = self.core.steps
        sent = self.sent.get((p.episode, p.step))
        if sent is not None and now - sent <= self.step_timeout:
            self.back.add(p.k)

    def lost(self, k: int) -> None:
        """Slave k left the run: its open span, if any, ends at the last step."""
        f = self.faults.get(k)
        if f is not None and f.demoted:
            f.restore(self.core.steps - 1)
        self.demoted.discard(k)
        self.behind.discard(k)

    def joined(self, k: int) -> None:
        self.faults.setdefault(k, SlaveFaults())

    def account(self, step: int, members: set[int], answered) -> None:
        """Each member's fault record after a step's collection, before its decision
        (counts, not entries)."""
        if members <= answered and not self.behind:
            return  # the common case: all in time, none behind
        n, back = self.core.steps, self.back
        for k in sorted(members):
            f = self.faults[k]
            if k in answered or k in back:
                if f.demoted:
                    f.restore(n)
                    self.demoted.discard(k)
                    self.event(f"slave {k} answers in time again: waited for from step {n + 1}")
                f.in_a_row, f.stalled = 0, False
                self.behind.discard(k)
                continue
            if f.demoted:  # not waited for: no deadline to miss
                if n - f.heard > MAX_LEAD:
                    f.restore(n)
                    f.stalled = True
                    self.demoted.discard(k)
                    self.event(
                        f"slave {k} is {n - f.heard} steps behind: waited for again from "
                        f"step {n + 1}, so that its backlog on the bus stays bounded"
                    )
                continue
            f.missed += 1
            f.in_a_row += 1
            self.behind.add(k)
            if f.in_a_row >= self.demote_after and not f.stalled:
                f.demote(n)
                self.demoted.add(k)
                self.event(f"slave {k} missed {f.in_a_row} deadlines in a row: not waited for from step {n + 1}")
            elif f.in_a_row == 1:
                self.event(f"slave {k} missed the {self.step_timeout:g} s deadline of step {step}")
        back.clear()

    def as_json(self) -> dict:
        return {str(k): f.as_json() for k, f in sorted(self.faults.items()) if f.missed}
