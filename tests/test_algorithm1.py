"""Algorithm 1 (dSARSA(λ)k) and the slave changes of section 4, rule by rule, by hand.

Every expected number below was worked out on paper from Algorithm 1 of Saito et al.
(2012), not read off the implementation. Indices follow the paper: at step n the slave
has s_n, r_n and the executed a_{n-1}; for n >= k+2 it

    lines 11-17  e(s_{n-2}, a_{n-k-2}) <- 1, e(s_{n-2}, other) <- 0, elsewhere e <- γλ e
    line 18      δ = r_{n-1} + γ Q(s_{n-1}, a_{n-k-1}) - Q(s_{n-2}, a_{n-k-2})
    line 20      Q <- Q + α δ e
    mod. 2       ŝ_n = Predict(s_{n-1}, {a_{n-k-1}}); t += [ŝ_n = s_n]; T += 1
    line 21      Memorize(s_{n-1}, a_{n-k-1}, s_n)
    line 22      ŝ_{n+k} = Predict(s_n, {a_{n-k}, ..., a_{n-1}})

Unless a test says otherwise: α = γ = λ = 0.5 (so γλ = 0.25), 3 states, 2 actions.
The executed actions in the scripts are chosen by the test (as a master would), and are
often not what the slave proposed: the slave must learn from the executed ones.
"""

from __future__ import annotations

import numpy as np
import pytest

from dsarsa.common.messages import NO_ACTION, Feedback
from dsarsa.slave.bank import DSarsaBank, LearnerOptions
from dsarsa.slave.policies import Policy
from tests.conftest import MODES

COMPILED = True


@pytest.fixture(autouse=True, params=MODES)
def mode(request):
    """Every test runs twice: its banks run the kernel compiled (numba, numpy buffers),
    then interpreted (Python lists)."""
    global COMPILED
    COMPILED = request.param
    yield request.param
    COMPILED = True


def make_bank(ks, n_states=3, n_actions=2, alpha=0.5, gamma=0.5, lam=0.5, policy="greedy", seed=0, **options):
    opt = LearnerOptions(alpha=alpha, gamma=gamma, lam=lam, policy=Policy.parse(policy), **options)
    rngs = [np.random.Generator(np.random.PCG64(seed + i)) for i in range(len(ks))]
    bank = DSarsaBank(n_states, n_actions, list(ks), opt, rngs, compiled=COMPILED)
    assert bank.compiled == COMPILED  # the mode asked for is the mode that runs
    return bank


class Script:
    """Feeds one episode to a bank step by step: start(s_0), then step(a_{n-1}, r_n, s_n)."""

    def __init__(self, bank: DSarsaBank, episode: int = 0):
        self.bank, self.episode, self.n = bank, episode, 0

    def start(self, s0: int):
        self.n = 0
        return self.bank.observe(Feedback(self.episode, 0, NO_ACTION, 0.0, s0))

    def step(self, action: int, reward: float, state: int, done=False, truncated=False):
        self.n += 1
        return self.bank.observe(Feedback(self.episode, self.n, action, reward, state, done, truncated))


def arr(rows):
    return np.array(rows, dtype=float)


# ---------------------------------------------------------------------------------------
# k = 0: lines 11-20 step by step, with and without clearing (lines 14-15)
# ---------------------------------------------------------------------------------------
# n : s_n  a_n(executed)  r_n
# 0 :  0      1            -
# 1 :  1      0           -1
# 2 :  2      1           -2
# 3 :  0      0           -3
# 4 :  1      0           -4
# 5 :  2      -           -5
K0_SCRIPT = [(1, -1.0, 1), (0, -2.0, 2), (1, -3.0, 0), (0, -4.0, 1), (0, -5.0, 2)]


def test_k0_nothing_is_learned_before_n_equals_2():
    bank = make_bank([0])
    sc = Script(bank)
    sc.start(0)
    sc.step(1, -1.0, 1)  # n = 1 < k + 2 = 2: line 25 only
    assert not bank.Q.any() and not bank.e.any() and not bank.counts.any()
    assert bank.tries[0] == 0


def test_k0_traces_and_q_after_each_step_replacing_with_clearing():
    bank = make_bank([0])
    sc = Script(bank)
    sc.start(0)
    sc.step(*K0_SCRIPT[0])
    props = {}
    expected = {
        # n=2: e(s0=0, a0=1) <- 1.  δ = r1 + γQ(s1=1,a1=0) - Q(0,1) = -1 + 0 - 0 = -1
        #      Q(0,1) = 0 + 0.5*(-1)*1 = -0.5
        2: (arr([[0, 1], [0, 0], [0, 0]]), arr([[0, -0.5], [0, 0], [0, 0]])),
        # n=3: decay: e(0,1) = 0.25; e(s1=1, a1=0) <- 1, e(1,1) <- 0.
        #      δ = r2 + γQ(s2=2,a2=1) - Q(1,0) = -2 + 0 - 0 = -2, αδ = -1
        #      Q(0,1) = -0.5 - 1*0.25 = -0.75; Q(1,0) = -1
        3: (arr([[0, 0.25], [1, 0], [0, 0]]), arr([[0, -0.75], [-1, 0], [0, 0]])),
        # n=4: decay: e(0,1) = 0.0625, e(1,0) = 0.25; e(s2=2, a2=1) <- 1.
        #      δ = r3 + γQ(s3=0,a3=0) - Q(2,1) = -3 + 0 - 0 = -3, αδ = -1.5
        #      Q(0,1) = -0.75 - 1.5*0.0625 = -0.84375; Q(1,0) = -1 - 1.5*0.25 = -1.375
        #      Q(2,1) = -1.5
        4: (arr([[0, 0.0625], [0.25, 0], [0, 1]]), arr([[0, -0.84375], [-1.375, 0], [0, -1.5]])),
        # n=5: decay: e(0,1) = 0.015625, e(1,0) = 0.0625, e(2,1) = 0.25;
        #      s_{n-2} = s3 = 0 with a3 = 0: e(0,0) <- 1 and e(0,1) <- 0 (line 15).
        #      δ = r4 + γQ(s4=1,a4=0) - Q(0,0) = -4 + 0.5*(-1.375) - 0 = -4.6875
        #      αδ = -2.34375
        #      Q(0,0) = -2.34375; Q(0,1) unchanged -0.84375 (trace cleared)
        #      Q(1,0) = -1.375 - 2.34375*0.0625 = -1.521484375
        #      Q(2,1) = -1.5 - 2.34375*0.25 = -2.0859375
        5: (arr([[1, 0], [0.0625, 0], [0, 0.25]]), arr([[-2.34375, -0.84375], [-1.521484375, 0], [0, -2.0859375]])),
    }
    for n, item in enumerate(K0_SCRIPT[1:], start=2):
        props[n] = sc.step(*item)
        e, q = expected[n]
        np.testing.assert_allclose(bank.e[0], e, rtol=0, atol=1e-12, err_msg=f"e at n={n}")
        np.testing.assert_allclose(bank.Q[0], q, rtol=0, atol=1e-12, err_msg=f"Q at n={n}")
    # line 23 with k = 0 reads Q(s_n, .): greedy, unique maxima here
    assert props[3][0].action == 0  # Q(s3=0) = [0, -0.75]
    assert props[4][0].action == 1  # Q(s4=1) = [-1.375, 0]  (master ran a4=0)
    assert props[5][0].action == 0  # Q(s5=2) = [0, -2.0859375]


def test_k0_plain_replacing_traces_without_clearing():
    """Schuitema's variant (clear_traces=False): line 15 is dropped, the other actions of
    s_{n-2} decay like everything else. Only step 5 differs from the clearing run."""
    bank = make_bank([0], clear_traces=False)
    sc = Script(bank)
    sc.start(0)
    for item in K0_SCRIPT:
        sc.step(*item)
    # e(0,1) = 0.25**3 = 0.015625 stays; Q(0,1) = -0.84375 - 2.34375*0.015625 = -0.88037109375
    np.testing.assert_allclose(bank.e[0], arr([[1, 0.015625], [0.0625, 0], [0, 0.25]]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        bank.Q[0], arr([[-2.34375, -0.88037109375], [-1.521484375, 0], [0, -2.0859375]]), rtol=0, atol=1e-12
    )


def test_k0_memorize_and_confidence_before_memorize():
    bank = make_bank([0])
    sc = Script(bank)
    p0 = sc.start(0)
    p1 = sc.step(*K0_SCRIPT[0])
    assert p0[0].confidence == 0.0 and p1[0].confidence == 0.0  # no prediction yet (T=0)
    seen = []
    for item in K0_SCRIPT[1:]:
        p = sc.step(*item)
        seen.append((int(bank.hits[0]), int(bank.tries[0]), p[0].confidence))
    # n=2: Predict(s1=1, a1=0): unseen -> 1 != s2=2            t=0 T=1
    #      (had Memorize(1,0,2) run first, it would be a hit)
    # n=3: Predict(s2=2, a2=1): unseen -> 2 != s3=0            t=0 T=2
    # n=4: Predict(s3=0, a3=0): unseen -> 0 != s4=1            t=0 T=3
    # n=5: Predict(s4=1, a4=0): memorized at n=2 -> 2 == s5=2  t=1 T=4, conf 1/4
    assert seen == [(0, 1, 0.0), (0, 2, 0.0), (0, 3, 0.0), (1, 4, 0.25)]
    c = bank.counts[0]
    assert c[1, 0, 2] == 2 and c[2, 1, 0] == 1 and c[0, 0, 1] == 1  # line 21 tallies
    assert c.sum() == 4
    assert bank.ml[0, 1, 0] == 2 and bank.ml[0, 2, 1] == 0 and bank.ml[0, 0, 0] == 1
    assert bank.ml[0, 0, 1] == 0 and bank.ml[0, 1, 1] == 1 and bank.ml[0, 2, 0] == 2  # unseen: s


def test_memorize_ties_go_to_lowest_state_and_majority_wins():
    bank = make_bank([0])
    sc = Script(bank)
    sc.start(1)
    sc.step(0, 0.0, 1)  # s1 = 1 (a0 = 0)
    sc.step(0, 0.0, 2)  # n=2: Memorize(s1=1, a1=0, 2): ml(1,0) = 2
    assert bank.ml[0, 1, 0] == 2
    sc.step(0, 0.0, 1)  # n=3: Memorize(s2=2, a2=0, 1)
    sc.step(0, 0.0, 0)  # n=4: Memorize(s3=1, a3=0, 0): counts 0:1, 2:1 tie -> 0
    assert bank.ml[0, 1, 0] == 0
    sc.step(0, 0.0, 1)  # n=5: Memorize(s4=0, a4=0, 1)
    sc.step(0, 0.0, 2)  # n=6: Memorize(s5=1, a5=0, 2): counts 0:1, 2:2 -> 2
    assert bank.ml[0, 1, 0] == 2
    assert list(bank.counts[0, 1, 0]) == [1, 0, 2]


# ---------------------------------------------------------------------------------------
# k = 1: the delayed indices of lines 12, 18, 21, 22 and modification 2
# ---------------------------------------------------------------------------------------
# n : s_n  a_n  r_n
# 0 :  0    1    -
# 1 :  0    1   -1
# 2 :  1    0   -2
# 3 :  2    0   -3
# 4 :  1    1   -4
# 5 :  0    1   -5
# 6 :  1    0   -6
# 7 :  2    -   -7
K1_SCRIPT = [(1, -1.0, 0), (1, -2.0, 1), (0, -3.0, 2), (0, -4.0, 1), (1, -5.0, 0), (1, -6.0, 1), (0, -7.0, 2)]


def test_k1_step_by_step():
    bank = make_bank([1])
    sc = Script(bank)
    sc.start(0)
    sc.step(*K1_SCRIPT[0])
    sc.step(*K1_SCRIPT[1])  # n = 2 < k + 2 = 3
    assert not bank.Q.any() and not bank.e.any() and bank.tries[0] == 0
    expected = {
        # n=3: e(s1=0, a0=1) <- 1; δ = r2 + γQ(s2=1, a1=1) - Q(0,1) = -2 -> Q(0,1) = -1
        #      conf: Predict(s2=1, a1=1) unseen -> 1 != s3=2; Memorize(1,1,2)
        3: (arr([[0, 1], [0, 0], [0, 0]]), arr([[0, -1], [0, 0], [0, 0]]), 0, 1),
        # n=4: e(0,1)=0.25; e(s2=1, a1=1) <- 1
        #      δ = r3 + γQ(s3=2, a2=0) - Q(1,1) = -3, αδ = -1.5
        #      Q(0,1) = -1 - 1.5*0.25 = -1.375, Q(1,1) = -1.5
        #      conf: Predict(s3=2, a2=0) unseen -> 2 != s4=1; Memorize(2,0,1)
        4: (arr([[0, 0.25], [0, 1], [0, 0]]), arr([[0, -1.375], [0, -1.5], [0, 0]]), 0, 2),
        # n=5: e(0,1)=0.0625, e(1,1)=0.25; e(s3=2, a2=0) <- 1
        #      δ = r4 + γQ(s4=1, a3=0) - Q(2,0) = -4, αδ = -2
        #      Q(0,1) = -1.375 - 2*0.0625 = -1.5, Q(1,1) = -1.5 - 2*0.25 = -2, Q(2,0) = -2
        #      conf: Predict(s4=1, a3=0) unseen -> 1 != s5=0; Memorize(1,0,0)
        5: (arr([[0, 0.0625], [0, 0.25], [1, 0]]), arr([[0, -1.5], [0, -2], [-2, 0]]), 0, 3),
        # n=6: e(0,1)=0.015625, e(2,0)=0.25; s4=1 with a3=0: e(1,0) <- 1, e(1,1) <- 0
        #      δ = r5 + γQ(s5=0, a4=1) - Q(1,0) = -5 + 0.5*(-1.5) - 0 = -5.75, αδ = -2.875
        #      Q(0,1) = -1.5 - 2.875*0.015625 = -1.544921875, Q(1,0) = -2.875,
        #      Q(2,0) = -2 - 2.875*0.25 = -2.71875, Q(1,1) stays -2
        #      conf: Predict(s5=0, a4=1) unseen -> 0 != s6=1; Memorize(0,1,1)
        6: (arr([[0, 0.015625], [1, 0], [0.25, 0]]), arr([[0, -1.544921875], [-2.875, -2], [-2.71875, 0]]), 0, 4),
        # n=7: e(1,0)=0.25, e(2,0)=0.0625; s5=0 with a4=1: e(0,1) <- 1, e(0,0) <- 0
        #      δ = r6 + γQ(s6=1, a5=1) - Q(0,1) = -6 + 0.5*(-2) + 1.544921875 = -5.455078125
        #      αδ = -2.7275390625
        #      Q(0,1) = -1.544921875 - 2.7275390625 = -4.2724609375
        #      Q(1,0) = -2.875 - 2.7275390625*0.25 = -3.556884765625
        #      Q(2,0) = -2.71875 - 2.7275390625*0.0625 = -2.88922119140625
        #      conf: Predict(s6=1, a5=1) = ml(1,1) = 2 == s7 = 2: hit, t=1, T=5
        7: (
            arr([[0, 1], [0.25, 0], [0.0625, 0]]),
            arr([[0, -4.2724609375], [-3.556884765625, -2], [-2.88922119140625, 0]]),
            1,
            5,
        ),
    }
    predicted = {}
    for n, item in enumerate(K1_SCRIPT[2:], start=3):
        p = sc.step(*item)
        e, q, t, T = expected[n]
        np.testing.assert_allclose(bank.e[0], e, rtol=0, atol=1e-12, err_msg=f"e at n={n}")
        np.testing.assert_allclose(bank.Q[0], q, rtol=0, atol=1e-12, err_msg=f"Q at n={n}")
        assert (bank.hits[0], bank.tries[0]) == (t, T), f"t, T at n={n}"
        assert p[0].confidence == pytest.approx(t / T)
        predicted[n] = int(bank.predicted_states(n)[0])
        if n == 4:
            assert p[0].action == 0  # ŝ5 = Predict(s4=1, {a3=0}) = 1 (unseen); Q(1)=[0,-1.5]
        if n == 5:
            assert p[0].action == 0  # ŝ6 = Predict(s5=0, {a4=1}) = 0; Q(0) = [0, -1.5]
    # line 22, k=1: ŝ_{n+1} = ml(s_n, a_{n-1})
    # n=3: ml(2, a2=0) unseen -> 2; n=4: ml(1, a3=0) unseen -> 1;
    # n=5: ml(0, a4=1) unseen -> 0; n=6: ml(1, a5=1) = 2; n=7: ml(2, a6=0) = 1 (from n=4)
    assert predicted == {3: 2, 4: 1, 5: 0, 6: 2, 7: 1}
    # line 21 used (s_{n-1}, a_{n-k-1}, s_n), never a_{n-1}:
    c = bank.counts[0]
    assert c[1, 1, 2] == 2 and c[2, 0, 1] == 1 and c[1, 0, 0] == 1 and c[0, 1, 1] == 1
    assert c.sum() == 5


# ---------------------------------------------------------------------------------------
# k = 2: the recursive Predict of line 22 (order of the pending actions)
# ---------------------------------------------------------------------------------------
# n : s_n  a_n
# 0 :  0    0
# 1 :  0    0
# 2 :  0    1
# 3 :  0    1
# 4 :  1    0      n=4: Memorize(s3=0, a1=0, 1)
# 5 :  2    1      n=5: Memorize(s4=1, a2=1, 2)
# 6 :  0    -      n=6: Memorize(s5=2, a3=1, 0)
K2_SCRIPT = [(0, -1.0, 0), (0, -1.0, 0), (1, -1.0, 0), (1, -1.0, 1), (0, -1.0, 2), (1, -1.0, 0)]


def test_k2_learning_starts_at_n_equals_4_and_predict_recursion_order():
    bank = make_bank([2])
    sc = Script(bank)
    sc.start(0)
    for item in K2_SCRIPT[:3]:
        sc.step(*item)  # n = 1..3 < k + 2 = 4
    assert not bank.Q.any() and not bank.counts.any() and bank.tries[0] == 0
    for item in K2_SCRIPT[3:]:
        sc.step(*item)
    assert bank.tries[0] == 3  # n = 4, 5, 6
    assert bank.ml[0, 0, 0] == 1 and bank.ml[0, 1, 1] == 2 and bank.ml[0, 2, 1] == 0
    # n=6: ŝ8 = Predict(s6=0, {a4=0, a5=1}): ŝ7 = ml(0, a4=0) = 1, ŝ8 = ml(1, a5=1) = 2.
    # (The reversed order would give ml(ml(0,1)=0, 0) = 1.)
    assert int(bank.predicted_states(6)[0]) == 2
    # δ at n=4 used r3 and Q(s3, a1) - Q(s2, a0): e(s2=0, a0=0) = 1, Q(0,0) = 0.5*(-1) = -0.5
    # n=5: e(0,0)=0.25; e(s3=0, a1=0) <- 1 (same pair); δ = r4 + γQ(s4=1, a2=1) - Q(0,0)
    #      = -1 + 0 + 0.5 = -0.5 -> Q(0,0) = -0.5 - 0.25 = -0.75
    # n=6: e(0,0)=0.25; e(s4=1, a2=1) <- 1; δ = r5 + γQ(s5=2, a3=1) - Q(1,1) = -1
    #      Q(0,0) = -0.75 - 0.5*0.25 = -0.875, Q(1,1) = -0.5
    np.testing.assert_allclose(bank.Q[0], arr([[-0.875, 0], [0, -0.5], [0, 0]]), atol=1e-12)


def test_predict_unseen_pair_returns_the_state_itself():
    bank = make_bank([3], n_states=4)
    sc = Script(bank)
    sc.start(2)
    for _n in range(1, 6):
        sc.step(0, 0.0, 2)  # all transitions (2, 0, 2): the model never left state 2
    sc.step(1, 0.0, 3)  # n=6: Memorize(s5=2, a2=0, 3)
    # k=3 memorizes from n=5 on: counts(2,0,2) = 1 (n=5), counts(2,0,3) = 1 (n=6): a tie,
    # so ml(2,0) is the lower index 2
    assert bank.ml[0, 2, 0] == 2
    # n=6: ŝ9 = Predict(s6=3, {a3=0, a4=0, a5=1}): (3,0), (3,0), (3,1) unseen -> 3
    assert int(bank.predicted_states(6)[0]) == 3


# ---------------------------------------------------------------------------------------
# Confidence scope: modification 1 inserts t <- 0, T <- 0 before line 9 (each episode)
# ---------------------------------------------------------------------------------------
def _two_episodes(scope):
    bank = make_bank([0], confidence_scope=scope)
    sc = Script(bank, episode=0)
    sc.start(0)
    for a, r, s in [(0, -1.0, 1), (0, -1.0, 2), (0, -1.0, 1)]:
        sc.step(a, r, s)
    # episode 0: n=2 Predict(1,0) unseen->1 != 2 miss; n=3 Predict(2,0) unseen->2 != 1 miss
    after0 = (int(bank.hits[0]), int(bank.tries[0]))
    sc.step(0, -1.0, 2, truncated=True)  # n=4: Predict(1,0)=2 == 2 hit (step body still runs)
    end0 = (int(bank.hits[0]), int(bank.tries[0]))
    sc = Script(bank, episode=1)
    p0 = sc.start(1)
    return bank, after0, end0, p0


def test_confidence_scope_episode_resets_t_and_T():
    bank, after0, end0, p0 = _two_episodes("episode")
    assert after0 == (0, 2) and end0 == (1, 3)
    assert (bank.hits[0], bank.tries[0]) == (0, 0) and p0[0].confidence == 0.0


def test_confidence_scope_run_keeps_t_and_T():
    bank, after0, end0, p0 = _two_episodes("run")
    assert end0 == (1, 3)
    assert (bank.hits[0], bank.tries[0]) == (1, 3)
    assert p0[0].confidence == pytest.approx(1 / 3)


def test_confidence_window_counts_the_last_w_predictions():
    """Not the paper's (a forgetting variant): W = 2. k=0, s = 0,1,2,1,2,1, a = 0."""
    plain, windowed = make_bank([0]), make_bank([0], confidence_window=2)
    out = {0: [], 2: []}
    for bank, w in ((plain, 0), (windowed, 2)):
        sc = Script(bank)
        sc.start(0)
        sc.step(0, -1.0, 1)
        for s in (2, 1, 2, 1):
            out[w].append(sc.step(0, -1.0, s)[0].confidence)
    # n=2 Predict(1,0) unseen -> 1 != 2 miss; n=3 Predict(2,0) unseen -> 2 != 1 miss;
    # n=4 Predict(1,0) = 2 hit; n=5 Predict(2,0) = 1 hit
    assert out[0] == [0.0, 0.0, pytest.approx(1 / 3), 0.5]  # t/T over all
    assert out[2] == [0.0, 0.0, 0.5, 1.0]  # hits among the last 2


def test_traces_reset_and_q_kept_at_each_episode_start():
    bank, *_ = _two_episodes("episode")
    assert not bank.e.any()  # lines 5-6
    assert bank.Q.any()  # Q is initialised once (lines 1-3)


# ---------------------------------------------------------------------------------------
# Terminal step
# ---------------------------------------------------------------------------------------
def test_terminal_update_k0_equals_sarsa_lambda_end_of_episode():
    """4 states, chain 0 -> 1 -> 2 -> 3 (terminal), all actions 1, reward -1."""

    def run(terminal_update):
        bank = make_bank([0], n_states=4, terminal_update=terminal_update)
        sc = Script(bank)
        sc.start(0)
        sc.step(1, -1.0, 1)
        sc.step(1, -1.0, 2)  # n=2: δ = -1 + 0 - 0 -> Q(0,1) = -0.5
        out = sc.step(1, -1.0, 3, done=True)
        return bank, out

    bank, out = run(False)
    assert out == []
    # Algorithm 1 as written: nothing learned at the terminal step N=3
    np.testing.assert_allclose(bank.Q[0], arr([[0, -0.5], [0, 0], [0, 0], [0, 0]]), atol=1e-12)
    bank, out = run(True)
    assert out == []
    # step-3 body: e(0,1)=0.25, e(1,1)=1; δ = r2 + γQ(2,1) - Q(1,1) = -1
    #   Q(0,1) = -0.5 - 0.5*0.25 = -0.625; Q(1,1) = -0.5
    # final:     e(0,1)=0.0625, e(1,1)=0.25, e(2,1)=1; δ = r3 - Q(2,1) = -1
    #   Q(0,1) = -0.625 - 0.5*0.0625 = -0.65625; Q(1,1) = -0.5 - 0.5*0.25 = -0.625
    #   Q(2,1) = -0.5
    np.testing.assert_allclose(bank.Q[0], arr([[0, -0.65625], [0, -0.625], [0, -0.5], [0, 0]]), atol=1e-12)


def test_terminal_update_k1_uses_a_N_minus_k_minus_1():
    """k=1: s = 0,0,1,2,3(terminal); a = 1,1,1,0; r_n = -n."""

    def run(terminal_update):
        bank = make_bank([1], n_states=4, terminal_update=terminal_update)
        sc = Script(bank)
        sc.start(0)
        sc.step(1, -1.0, 0)
        sc.step(1, -2.0, 1)
        sc.step(1, -3.0, 2)  # n=3: e(s1=0, a0=1) = 1; δ = r2 + γQ(1, a1) - Q(0,1) = -2
        sc.step(0, -4.0, 3, done=True)
        return bank

    bank = run(False)
    np.testing.assert_allclose(bank.Q[0], arr([[0, -1], [0, 0], [0, 0], [0, 0]]), atol=1e-12)
    bank = run(True)
    # step-4 body: e(0,1)=0.25; e(s2=1, a1=1) = 1; δ = r3 + γQ(s3=2, a2=1) - Q(1,1) = -3
    #   Q(0,1) = -1 - 1.5*0.25 = -1.375, Q(1,1) = -1.5
    # final: e(0,1)=0.0625, e(1,1)=0.25, e(s3=2, a_{N-k-1}=a2=1)=1; δ = r4 - Q(2,1) = -4
    #   Q(0,1) = -1.375 - 2*0.0625 = -1.5, Q(1,1) = -1.5 - 2*0.25 = -2, Q(2,1) = -2
    #   (a3 = 0 was still in flight: Q(2,0) must stay 0)
    np.testing.assert_allclose(bank.Q[0], arr([[0, -1.5], [0, -2], [0, -2], [0, 0]]), atol=1e-12)


def test_terminal_update_bootstraps_on_nothing_after_a_revisit():
    """k=0: s = 0, 1, 0, 1, 2 (terminal); all actions 1; r = -1. Here Q(s_{N-1}, a_{N-1})
    is already non-zero when the final δ = r_N - Q(s_{N-1}, a_{N-1}) is taken."""
    bank = make_bank([0])
    sc = Script(bank)
    sc.start(0)
    for s in (1, 0, 1):
        sc.step(1, -1.0, s)
    # n=2: e(0,1)=1; δ = -1 -> Q(0,1) = -0.5
    # n=3: e(0,1)=0.25, e(1,1)=1; δ = -1 + 0.5*Q(0,1) - Q(1,1) = -1.25, αδ = -0.625
    #      Q(0,1) = -0.5 - 0.625*0.25 = -0.65625, Q(1,1) = -0.625
    np.testing.assert_allclose(bank.Q[0], arr([[0, -0.65625], [0, -0.625], [0, 0]]), atol=1e-12)
    sc.step(1, -1.0, 2, done=True)
    # n=4 body: e(1,1)=0.25, e(0,1) <- 1; δ = -1 + 0.5*(-0.625) + 0.65625 = -0.65625
    #      αδ = -0.328125: Q(0,1) = -0.984375, Q(1,1) = -0.625 - 0.328125*0.25 = -0.70703125
    # final: e(0,1)=0.25, e(1,1) <- 1; δ = -1 - (-0.70703125) = -0.29296875
    #      αδ = -0.146484375: Q(0,1) = -0.984375 - 0.146484375*0.25 = -1.02099609375
    #      Q(1,1) = -0.70703125 - 0.146484375 = -0.853515625
    np.testing.assert_allclose(bank.Q[0], arr([[0, -1.02099609375], [0, -0.853515625], [0, 0]]), atol=1e-12)


def test_truncation_runs_the_step_body_but_no_terminal_bootstrap_cut():
    bank = make_bank([0], n_states=4)
    sc = Script(bank)
    sc.start(0)
    sc.step(1, -1.0, 1)
    sc.step(1, -1.0, 2)
    sc.step(1, -1.0, 3, truncated=True)
    # as the terminal case up to the step-3 body, without the final δ = r3 - Q(2,1)
    np.testing.assert_allclose(bank.Q[0], arr([[0, -0.625], [0, -0.5], [0, 0], [0, 0]]), atol=1e-12)


# ---------------------------------------------------------------------------------------
# early_predict and the n < k + 2 branch (line 25)
# ---------------------------------------------------------------------------------------
def _learned_k2_model(early):
    bank = make_bank([2], early_predict=early)
    sc = Script(bank, episode=0)
    sc.start(0)
    for item in K2_SCRIPT:
        sc.step(*item)
    sc.step(0, -1.0, 1, truncated=True)  # n=7: Memorize(s6=0, a4=0, 1)
    # model: ml(0,0) = 1, ml(1,1) = 2, ml(2,1) = 0; everything else unseen
    return bank, Script(bank, episode=1)


def test_without_early_predict_line_25_acts_on_s_n_until_k_plus_2():
    bank, sc = _learned_k2_model(False)
    sc.start(2)
    assert int(bank.predicted_states(0)[0]) == 2
    sc.step(1, -1.0, 2)
    assert int(bank.predicted_states(1)[0]) == 2
    sc.step(0, -1.0, 2)
    assert int(bank.predicted_states(2)[0]) == 2
    sc.step(1, -1.0, 0)
    assert int(bank.predicted_states(3)[0]) == 0
    sc.step(1, -1.0, 1)
    # n=4 = k+2: ŝ6 = Predict(s4=1, {a2=1, a3=1}) = ml(ml(1,1)=2, 1) = 0
    assert int(bank.predicted_states(4)[0]) == 0


def test_early_predict_rolls_through_the_actions_sent_so_far():
    bank, sc = _learned_k2_model(True)
    sc.start(2)
    assert int(bank.predicted_states(0)[0]) == 2  # nothing sent yet
    sc.step(1, -1.0, 2)  # hold: s1 = s0
    assert int(bank.predicted_states(1)[0]) == 0  # ml(2, a0=1) = 0
    sc.step(0, -1.0, 2)
    assert int(bank.predicted_states(2)[0]) == 1  # ml(ml(2,1)=0, a1=0) = 1
    sc.step(1, -1.0, 0)  # a0 applied: 2 -> 0
    assert int(bank.predicted_states(3)[0]) == 2  # ml(ml(0, a1=0)=1, a2=1) = 2
    assert bank.tries[0] == 0  # still no confidence before k+2


def test_schuitema_variant_acts_on_s_n_and_does_not_predict():
    bank = make_bank([2], predict=False, clear_traces=False)
    sc = Script(bank)
    sc.start(0)
    for item in K2_SCRIPT:
        sc.step(*item)
    assert int(bank.predicted_states(6)[0]) == 0  # s6 itself
    assert bank.tries[0] == 0 and not bank.counts.any()
    # the Q updates are the same as with prediction (the trace is the same here)
    np.testing.assert_allclose(bank.Q[0], arr([[-0.875, 0], [0, -0.5], [0, 0]]), atol=1e-12)


def test_feedback_out_of_order_is_refused():
    bank = make_bank([0])
    sc = Script(bank)
    sc.start(0)
    with pytest.raises(ValueError):
        bank.observe(Feedback(0, 2, 0, -1.0, 1))
