"""A slave's history grows by one step per Feedback, in order: a stacked bank and a bank of
one, compiled and interpreted, refuse the same out-of-order Feedback with the same
message, and take the right next step after it as if nothing had come."""

from __future__ import annotations

import re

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


@pytest.mark.parametrize(
    "bad, expected",
    [
        (Feedback(0, 4, 2, -1.0, 2), "feedback action must be in [0, 2), got 2"),
        (Feedback(0, 4, 10**9, -1.0, 2), "feedback action must be in [0, 2), got 1000000000"),
        (Feedback(0, 4, 0, -1.0, 4), "feedback state must be in [0, 4), got 4"),
        (Feedback(0, 4, 0, -1.0, -1), "feedback state must be in [0, 4), got -1"),
        (Feedback(0, 0, NO_ACTION, 0.0, 10**9), "feedback state must be in [0, 4), got 1000000000"),
    ],
)
def test_a_state_or_action_outside_the_world_is_refused_and_changes_nothing(bad, expected):
    """The compiled kernel indexes its tables unchecked: the bank refuses what lies outside
    them (a crash or another slave's table otherwise), in both modes, and learns on as if
    nothing had come."""
    twins = learners()  # the same learners, fed the same stream without the bad feedback
    for name, learner in learners().items():
        for one in (learner, twins[name]):
            one.observe(Feedback(0, 0, NO_ACTION, 0.0, 0))
            for n in range(1, 4):
                one.observe(Feedback(0, n, n % 2, -1.0, n))
        before = (learner.Q.tobytes(), learner.e.tobytes(), learner.counts.tobytes())
        with pytest.raises(ValueError, match=re.escape(expected)):
            learner.observe(bad)
        assert (learner.Q.tobytes(), learner.e.tobytes(), learner.counts.tobytes()) == before, name
        nxt = Feedback(0, 4, 0, -1.0, 3)
        assert list(learner.observe(nxt)) == list(twins[name].observe(nxt)), name


def test_numpy_float32_options_still_learn_in_float64_alike_in_both_modes():
    """An option given as a numpy float32 is read as a Python float: the interpreted lists
    stay float64, as the compiled arrays are."""
    opt = LearnerOptions(
        alpha=np.float32(0.3), gamma=np.float32(0.9), lam=np.float32(0.5), policy=Policy.parse("greedy")
    )
    banks = [DSarsaBank(4, 2, [0, 1], opt, [rng(i) for i in range(2)], compiled=c) for c in (True, False)]
    for b in banks:
        b.observe(Feedback(0, 0, NO_ACTION, 0.0, 0))
        for n in range(1, 30):
            b.observe(Feedback(0, n, n % 2, -1.0, (n * 3) % 4))
    assert all(type(x) is float for x in banks[1]._Q)
    assert banks[0].Q.tobytes() == banks[1].Q.tobytes()
