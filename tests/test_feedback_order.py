"""A slave's history grows by one step per Feedback, in order: a stacked bank and a bank of
one, compiled and interpreted, refuse the same out-of-order Feedback with the same
message, and take the right next step after it as if nothing had come."""

from __future__ import annotations

import numpy as np
import pytest

from dsarsa.common.messages import NO_ACTION, Feedback
from dsarsa.slave.bank import DSarsaBank, LearnerOptions
from dsarsa.slave.policies import Policy

OPT = LearnerOptions(alpha=0.5, gamma=0.9, lam=0.5, policy=Policy.parse("softmax:1"))


def rng(i: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(i))


def learners():
    return {
        "interpreted bank of one": DSarsaBank(4, 2, [1], OPT, [rng(0)], compiled=False),
        "bank of one": DSarsaBank(4, 2, [1], OPT, [rng(0)]),
        "bank": DSarsaBank(4, 2, [0, 1, 2], OPT, [rng(i) for i in range(3)]),
        "interpreted bank": DSarsaBank(4, 2, [0, 1, 2], OPT, [rng(i) for i in range(3)], compiled=False),
    }


@pytest.mark.parametrize(
    "bad, expected",
    [
        (Feedback(0, 5, 1, -1.0, 2), "episode 0 step 5, expected episode 0 step 4"),  # a step skipped
        (Feedback(0, 3, 1, -1.0, 2), "episode 0 step 3, expected episode 0 step 4"),  # a repeat
        (Feedback(1, 4, 1, -1.0, 2), "episode 1 step 4, expected episode 0 step 4"),  # another episode
        (Feedback(0, 4, NO_ACTION, -1.0, 2), "episode 0 step 4, expected episode 0 step 4"),  # no action
    ],
)
def test_both_forms_refuse_an_out_of_order_feedback_alike_and_go_on(bad, expected):
    got = {}
    for name, learner in learners().items():
        learner.observe(Feedback(0, 0, NO_ACTION, 0.0, 0))
        for n in range(1, 4):
            learner.observe(Feedback(0, n, n % 2, -1.0, n))
        with pytest.raises(ValueError) as info:
            learner.observe(bad)
        got[name] = str(info.value)
        after = learner.observe(Feedback(0, 4, 0, -1.0, 3))
        assert [p.step for p in after] == [4] * len(after) and after, name
    assert set(got.values()) == {f"feedback out of order: {expected}"}, got
    interpreted, one = learners()["interpreted bank of one"], learners()["bank of one"]
    for learner in (interpreted, one):  # equal proposals after the same refused stream
        learner.observe(Feedback(0, 0, NO_ACTION, 0.0, 0))
        with pytest.raises(ValueError):
            learner.observe(Feedback(0, 2, 1, -1.0, 1))
    assert interpreted.observe(Feedback(0, 1, 1, -1.0, 1)) == one.observe(Feedback(0, 1, 1, -1.0, 1))
