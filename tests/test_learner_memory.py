"""The learners' memory is bounded: what they hold grows with what they have seen, never
with the length of an episode or a run.

A DSarsaBank keeps its history in a ring of H >= kmax + 3 steps (Algorithm 1 reads at most
kmax + 2 steps back), its traces in a list of the live ones and its model in a table of the
successors seen. Where the ring wraps and when the list and the table make room is only a
matter of layout, so a bank whose ring never wraps in these episodes and that starts with
room to spare, and one whose ring wraps every few steps and that starts with room for one
trace and one count, must give the same proposals and tables, bit for bit, over episodes
many times longer than k. MbsRmax cuts its history back every TRIM_EVERY steps: cutting
it every step and never must likewise change no bit.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dsarsa.common.messages import NO_ACTION, Feedback
from dsarsa.common.seeding import generator
from dsarsa.slave import kernel
from dsarsa.slave.bank import DSarsaBank, LearnerOptions
from dsarsa.slave.mbs import MbsRmax
from dsarsa.slave.policies import Policy
from tests.conftest import MODES

NEVER = 10**9
TABLES = ("Q", "e", "counts", "ml", "hits", "tries", "confidence")
WIDE = 200
"""The delay of a slave that only widens its bank's ring (to H = 256, longer than any
episode here): it never learns in these episodes."""


def trimming(cls, every):
    """`cls` with the history cut back every `every` steps."""
    return type(f"{cls.__name__}Trim{every}", (cls,), {"TRIM_EVERY": every})


class TightBank(DSarsaBank):
    """Room for one live trace and one count per slave at first, and one decision's
    uniforms drawn at a time."""

    LIVE_START = 1
    COUNTS_START = 1
    BLOCK = 1


class RoomyBank(DSarsaBank):
    """Room to spare, and uniforms drawn in large blocks."""

    LIVE_START = 2048
    COUNTS_START = 2048
    BLOCK = 4096


def ring(bank: DSarsaBank) -> int:
    """The bank's ring size H."""
    return int(bank._st[kernel.H_])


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
@pytest.mark.parametrize("compiled", MODES)
def test_the_ring_and_the_room_change_no_bit(
    compiled, ks, every, seed, policy, early, predict, terminal, window, lengths
):
    """A tight bank whose ring wraps every H <= 2(kmax + 3) steps against a roomy bank whose
    ring (widened by a slave of delay WIDE) never wraps: the same slaves, bit for bit."""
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
    K, k = len(ks), ks[-1]
    wraps = TightBank(S, A, ks, opt, [generator(seed, "slave", j) for j in ks], compiled=compiled)
    whole = RoomyBank(S, A, ks + [WIDE], opt, [generator(seed, "slave", j) for j in ks + [WIDE]], compiled=compiled)
    assert ring(wraps) <= 2 * (k + 3) and ring(whole) > max(lengths)
    mbs = [
        trimming(MbsRmax, t)(S, A, k, 0.9, 4, 2, 3.0, generator(seed, "slave", k), early_predict=early)
        for t in (every, NEVER)
    ]
    for fb in stream(np.random.default_rng(seed), S, A, lengths):
        got, want = wraps.observe(fb), whole.observe(fb)
        assert got == want[:K]
        for name in TABLES:
            np.testing.assert_array_equal(getattr(wraps, name), getattr(whole, name)[:K], err_msg=name)
        assert wraps.predicted_states(fb.step).tolist() == whole.predicted_states(fb.step)[:K].tolist()
        assert mbs[0].observe(fb) == mbs[1].observe(fb)
    for name in ("Q", "counts", "visits", "reward_sum", "ml"):
        np.testing.assert_array_equal(getattr(mbs[0], name), getattr(mbs[1], name), err_msg=name)
    assert (mbs[0].hits, mbs[0].tries) == (mbs[1].hits, mbs[1].tries)


def test_one_endless_episode_keeps_a_bounded_memory():
    """20,000 steps of one episode of random feedback: each bank's buffers are bounded by
    what it has seen (its ring by kmax; its live traces by K·S·A; its count table by a few
    times the successors it holds, which are exactly those seen) and end where a bank of
    very different room ends, bit for bit; MbsRmax's history holds at most TRIM_EVERY steps
    beyond the k+2 Algorithm 1 reads."""
    S, A, steps = 10, 3, 20_000
    opt = LearnerOptions(alpha=0.05, gamma=0.2, lam=0.4, policy=Policy.parse("softmax:0.5"))
    ks = list(range(16))
    banks = {
        "bank": DSarsaBank(S, A, ks, opt, [generator(0, "slave", k) for k in ks]),
        "tight bank": TightBank(S, A, ks, opt, [generator(0, "slave", k) for k in ks]),
        "slave": DSarsaBank(S, A, [5], opt, [generator(0, "slave", 5)], compiled=False),
    }
    mbs = MbsRmax(S, A, 5, 0.9, 3, 1, 10.0, generator(0, "slave", 5))
    fixed = {name: (len(b._st), len(b._fs), len(b._U), len(b._Q), len(b._pos)) for name, b in banks.items()}
    seen = {name: set() for name in banks}
    states, actions = [], []
    rng = np.random.default_rng(1)
    for fb in stream(rng, S, A, [steps]):
        n = fb.step
        states.append(fb.state)
        if n:
            actions.append(fb.action)
        props = {name: b.observe(fb) for name, b in banks.items()}
        assert props["bank"] == props["tight bank"] and props["bank"][5:6] == props["slave"], n
        mbs.observe(fb)
        for name, b in banks.items():
            for i, k in enumerate(b.ks):  # line 21's (slave, s_{n-1}, a_{n-k-1}, s_n)
                if n >= k + 2:
                    seen[name].add((i, states[n - 1], actions[n - k - 1], states[n]))
    for name, b in banks.items():
        K = len(b.ks)
        assert ring(b) == (32 if K == 16 else 8), name  # the smallest power of two >= max(4, kmax + 3)
        assert (len(b._st), len(b._fs), len(b._U), len(b._Q), len(b._pos)) == fixed[name], name
        assert b.live_traces <= len(b._live) <= 2 * (K * S * A + 2 * K), name
        assert np.count_nonzero(b.e) <= b.live_traces <= K * S * A, name
        assert b.model_size == len(seen[name]) <= K * S * A * S, name
        assert set(zip(*np.nonzero(b.counts), strict=True)) == seen[name], name
        assert len(b._hk) <= max(b.COUNTS_START * K * 2, 8 * (b.model_size + K)), name
    for name in TABLES:
        np.testing.assert_array_equal(getattr(banks["bank"], name), getattr(banks["tight bank"], name), err_msg=name)
        np.testing.assert_array_equal(getattr(banks["bank"], name)[5:6], getattr(banks["slave"], name), err_msg=name)
    assert len(mbs._actions) <= 5 + 2 + mbs.TRIM_EVERY
    assert len(mbs._states) <= 3 + mbs.TRIM_EVERY
