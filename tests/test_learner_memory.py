"""The learners keep a bounded history: only the tail Algorithm 1 reads.

Cutting the history back is only a change of indexing, so a learner that cuts it every
step (TRIM_EVERY = 1) and one that never does (the whole episode, as before) must give
the same proposals and tables, bit for bit, over episodes many times longer than k.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dsarsa.common.messages import NO_ACTION, Feedback
from dsarsa.common.seeding import generator
from dsarsa.slave.bank import DSarsaBank, LearnerOptions
from dsarsa.slave.mbs import MbsRmax
from dsarsa.slave.policies import Policy
from dsarsa.slave.single import Slave

NEVER = 10**9
TABLES = ("Q", "e", "counts", "ml", "hits", "tries", "confidence")


def trimming(cls, every):
    """`cls` with the history cut back every `every` steps."""
    return type(f"{cls.__name__}Trim{every}", (cls,), {"TRIM_EVERY": every})


def stream(rng, S, A, lengths):
    """Random feedback: episodes of the given lengths, alternately done and truncated."""
    for ep, length in enumerate(lengths):
        yield Feedback(ep, 0, NO_ACTION, 0.0, int(rng.integers(S)), length == 0)
        for n in range(1, length + 1):
            yield Feedback(
                ep,
                n,
                int(rng.integers(A)),
                float(rng.normal(0, 2)),
                int(rng.integers(S)),
                n == length and ep % 2 == 0,
                n == length and ep % 2 == 1,
            )


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    ks=st.lists(st.integers(0, 9), min_size=1, max_size=4, unique=True).map(sorted),
    every=st.sampled_from([1, 2, 3, 7]),
    seed=st.integers(0, 2**16),
    policy=st.sampled_from(["greedy", "softmax:0.8", "egreedy:0.2"]),
    early=st.booleans(),
    predict=st.booleans(),
    terminal=st.booleans(),
    window=st.sampled_from([0, 3]),
    lengths=st.lists(st.integers(0, 90), min_size=1, max_size=3),
)
def test_cutting_the_history_changes_no_bit(ks, every, seed, policy, early, predict, terminal, window, lengths):
    S, A = 5, 3
    opt = LearnerOptions(
        alpha=0.4,
        gamma=0.9,
        lam=0.7,
        policy=Policy.parse(policy),
        predict=predict,
        early_predict=early,
        terminal_update=terminal,
        confidence_window=window,
    )
    k = ks[-1]
    pairs = [
        (
            trimming(Slave, every)(S, A, k, opt, generator(seed, "slave", k)),
            trimming(Slave, NEVER)(S, A, k, opt, generator(seed, "slave", k)),
        ),
        (
            trimming(DSarsaBank, every)(S, A, ks, opt, [generator(seed, "slave", j) for j in ks]),
            trimming(DSarsaBank, NEVER)(S, A, ks, opt, [generator(seed, "slave", j) for j in ks]),
        ),
    ]
    mbs = [
        trimming(MbsRmax, t)(S, A, k, 0.9, 4, 2, 3.0, generator(seed, "slave", k), early_predict=early)
        for t in (every, NEVER)
    ]
    for fb in stream(np.random.default_rng(seed), S, A, lengths):
        for cut, whole in pairs:
            assert cut.observe(fb) == whole.observe(fb)
            for name in TABLES:
                np.testing.assert_array_equal(getattr(cut, name), getattr(whole, name), err_msg=name)
        assert mbs[0].observe(fb) == mbs[1].observe(fb)
    for name in ("Q", "counts", "visits", "reward_sum", "ml"):
        np.testing.assert_array_equal(getattr(mbs[0], name), getattr(mbs[1], name), err_msg=name)
    assert (mbs[0].hits, mbs[0].tries) == (mbs[1].hits, mbs[1].tries)


def test_one_endless_episode_keeps_a_bounded_history():
    """20,000 steps of one episode: the history holds at most TRIM_EVERY steps beyond
    the k+2 (bank: kmax+2) that Algorithm 1 reads."""
    S, A, steps = 10, 3, 20_000
    opt = LearnerOptions(alpha=0.05, gamma=0.2, lam=0.4, policy=Policy.parse("softmax:0.5"))
    learners = {
        "slave": (Slave(S, A, 5, opt, generator(0, "slave", 5)), 5),
        "bank": (DSarsaBank(S, A, list(range(16)), opt, [generator(0, "slave", k) for k in range(16)]), 15),
        "mbs": (MbsRmax(S, A, 5, 0.9, 3, 1, 10.0, generator(0, "slave", 5)), 5),
    }
    rng = np.random.default_rng(1)
    for fb in stream(rng, S, A, [steps]):
        for learner, _ in learners.values():
            learner.observe(fb)
    for name, (learner, k) in learners.items():
        bound = k + 2 + learner.TRIM_EVERY
        assert len(learner._actions) <= bound, name
        assert len(learner._states) <= 3 + learner.TRIM_EVERY, name
        if name == "bank":
            assert len(learner._acts) == bound and len(learner._rewards) <= 2 + learner.TRIM_EVERY
