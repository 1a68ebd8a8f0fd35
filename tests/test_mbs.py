"""MBS+R-max (Walsh et al. 2007): known pairs, optimism, T-step value iteration, rollout,
and the warm-up it shares with dSARSA(λ)k (Algorithm 1 line 10: nothing is learned before
n = k+2, and before it the action is chosen at s_n unless early_predict).

Hand computations with γ = 0.5 and horizon T = 3. An unknown pair is worth the R-max
value of T steps of R_max: R_max (1 + γ + γ²).
"""

from __future__ import annotations

import numpy as np

from dsarsa.common.messages import NO_ACTION, Feedback
from dsarsa.common.seeding import generator
from dsarsa.slave.mbs import MbsRmax


def make(k=0, k1=1, r_max=1.0, n_states=3, n_actions=2, horizon=3, gamma=0.5, seed=0, early_predict=False):
    return MbsRmax(
        n_states, n_actions, k, gamma, horizon, k1, r_max, generator(seed, "slave", k), early_predict=early_predict
    )


# k = 0 learns from n = k+2 = 2: the first transition, here (0, 0) -> 0 with r = -5, is
# the warm-up's and is never memorized.
WARM = (0, -5.0, 0, False)


def model(agent):
    """Everything the model learns from transitions."""
    return (
        agent.counts.tolist(),
        agent.visits.tolist(),
        agent.reward_sum.tolist(),
        agent.ml.tolist(),
        agent.hits,
        agent.tries,
    )


def feed(agent, script, episode=0, s0=0):
    """script: (a_{n-1}, r_n, s_n, done) for n = 1, 2, ...; returns every proposal list."""
    out = [agent.observe(Feedback(episode, 0, NO_ACTION, 0.0, s0))]
    for n, (a, r, s, done) in enumerate(script, start=1):
        out.append(agent.observe(Feedback(episode, n, a, r, s, done)))
    return out


def test_unknown_pairs_are_optimistic():
    agent = make(r_max=1.0)
    # 1 + 0.5 + 0.25 = 1.75 everywhere
    np.testing.assert_allclose(agent.Q, np.full((3, 2), 1.75))
    agent = make(r_max=4.0, horizon=2)
    np.testing.assert_allclose(agent.Q, np.full((3, 2), 6.0))  # 4 + 0.5*4


def test_value_iteration_on_a_chain_with_a_terminal_state():
    agent = make(k1=1, r_max=1.0)
    feed(agent, [WARM, (1, -1.0, 1, False)])
    assert agent.visits.sum() == 1 and agent.visits[0, 0] == 0  # WARM was not learned
    # (0,1) -> 1 with r = -1 is known (K1 = 1).
    # iter 1: Q(0,1) = -1 + 0.5*V0(1) = -1 + 0 = -1;        V1 = [1, 1, 1]
    # iter 2: Q(0,1) = -1 + 0.5*1 = -0.5, unknown 1.5;      V2 = [1.5, 1.5, 1.5]
    # iter 3: Q(0,1) = -1 + 0.5*1.5 = -0.25, unknown 1.75
    np.testing.assert_allclose(agent.Q, [[1.75, -0.25], [1.75, 1.75], [1.75, 1.75]])
    agent = make(k1=1, r_max=1.0)
    feed(agent, [WARM, (1, -1.0, 1, False), (1, -1.0, 2, True)])
    # now (1,1) -> 2 (terminal, V = 0) with r = -1 is known too.
    # iter 1: Q(0,1) = -1, Q(1,1) = -1 + 0.5*0 = -1;  V1 = [1, 1, 0]
    # iter 2: Q(0,1) = -1 + 0.5*V1(1) = -0.5, Q(1,1) = -1 + 0.5*V1(2) = -1;
    #         unknown 1.5;  V2 = [1.5, 1.5, 0]
    # iter 3: Q(0,1) = -1 + 0.5*1.5 = -0.25, Q(1,1) = -1, unknown 1.75
    np.testing.assert_allclose(agent.Q, [[1.75, -0.25], [1.75, -1.0], [1.75, 1.75]])


def test_a_pair_becomes_known_after_k1_visits_and_its_model_is_then_frozen():
    agent = make(k1=2, r_max=1.0)
    feed(agent, [WARM, (1, -1.0, 1, False)])  # (0,1) -> 1, visit 1 of 2
    assert agent.visits[0, 1] == 1
    np.testing.assert_allclose(agent.Q, np.full((3, 2), 1.75))  # still unknown
    agent = make(k1=2, r_max=1.0)
    feed(
        agent,
        [
            WARM,
            (1, -1.0, 1, False),  # (0,1) -> 1, r = -1
            (0, -1.0, 0, False),  # (1,0) -> 0 (visit 1 of 2)
            (1, -3.0, 2, False),
        ],
    )  # (0,1) -> 2, r = -3: known now
    # P(1|0,1) = P(2|0,1) = 0.5, R(0,1) = (-1 - 3)/2 = -2
    # iter 1: Q(0,1) = -2 + 0 = -2;                  V1 = [1, 1, 1]
    # iter 2: Q(0,1) = -2 + 0.5*(0.5*1 + 0.5*1) = -1.5;   V2 = [1.5]*3
    # iter 3: Q(0,1) = -2 + 0.5*1.5 = -1.25
    expected = [[1.75, -1.25], [1.75, 1.75], [1.75, 1.75]]
    np.testing.assert_allclose(agent.Q, expected)
    assert agent.ml[0, 1] == 1  # tie 1:1 -> lowest index
    # a third visit (with another outcome and reward) changes nothing: R-max freezes it
    agent.observe(Feedback(0, 5, 0, -1.0, 0))  # (2,0) -> 0
    agent.observe(Feedback(0, 6, 1, -9.0, 0))  # (0,1) -> 0, r = -9
    assert agent.visits[0, 1] == 2 and list(agent.counts[0, 1]) == [0, 1, 1]
    assert agent.reward_sum[0, 1] == -4.0
    np.testing.assert_allclose(agent.Q, expected)


# k = 1 (learning from n = 3):
# n : a_{n-1}  s_n   transition (s_{n-1}, a_{n-k-1}) -> s_n
# 1 :   1       0    nothing applied yet (hold)
# 2 :   0       1    (0, a0=1) -> 1: n < k+2, the warm-up's, not learned
# 3 :   1       0    (1, a1=0) -> 0
# 4 :   x       1    (0, a2=1) -> 1
K1_SCRIPT = [(1, -1.0, 0, False), (0, -1.0, 1, False), (1, -1.0, 0, False)]


def test_model_learns_from_the_k_delayed_action():
    agent = make(k=1, k1=1, r_max=0.0)
    feed(agent, K1_SCRIPT + [(0, -1.0, 1, False)])
    assert agent.visits.sum() == 2
    assert agent.visits[1, 0] == 1 and agent.visits[0, 1] == 1
    assert agent.ml[1, 0] == 0 and agent.ml[0, 1] == 1
    # not the latest actions: (s2=1, a2=1) at n=3, (s3=0, a3=0) at n=4
    assert agent.visits[1, 1] == 0 and agent.visits[0, 0] == 0


def _rollout_action(last_action):
    """k = 1, R_max = 0. After n=4 the known pairs are (1,0) -> 0 and (0,1) -> 1, r = -1:
    Q(0,1) = -1 + 0.5*V(1) = -1 and Q(1,0) = -1 + 0.5*V(0) = -1 (V = 0 elsewhere), so
    Q = [[0, -1], [-1, 0], [0, 0]]: greedy is 0 in state 0 and 1 in state 1."""
    agent = make(k=1, k1=1, r_max=0.0)
    out = feed(agent, K1_SCRIPT + [(last_action, -1.0, 1, False)])
    np.testing.assert_allclose(agent.Q, [[0, -1], [-1, 0], [0, 0]])
    return out[-1][0].action


def test_action_is_greedy_at_the_state_rolled_through_the_pending_action():
    # n=4 = k+2+1, s4 = 1, pending a3 = 0: ŝ5 = ml(1, 0) = 0 -> greedy at state 0 is 0
    # (acting at s4 = 1 itself would give 1)
    assert _rollout_action(0) == 0
    # pending a3 = 1: ŝ5 = ml(1, 1) unseen -> 1 -> greedy at state 1 is action 1
    assert _rollout_action(1) == 1


# k = 2 (learning from n = 4). Episode 0 teaches ml(0,0) = 1, ml(1,1) = 2, ml(2,1) = 0:
# n : a_{n-1}  s_n   learned (s_{n-1}, a_{n-3}) -> s_n
# 1 :   0       0
# 2 :   0       0
# 3 :   1       0    (n < 4: (0, a0=0) -> 0 is the warm-up's, not learned)
# 4 :   1       1    (0, a1=0) -> 1
# 5 :   0       2    (1, a2=1) -> 2
# 6 :   1       0    (2, a3=1) -> 0
# 7 :   0       1    (0, a4=0) -> 1, truncated
K2_SCRIPT = [
    (0, -1.0, 0, False),
    (0, -1.0, 0, False),
    (1, -1.0, 0, False),
    (1, -1.0, 1, False),
    (0, -1.0, 2, False),
    (1, -1.0, 0, False),
]


def _k2_model(early_predict):
    agent = make(k=2, early_predict=early_predict)
    feed(agent, K2_SCRIPT[:3])
    assert agent.visits.sum() == 0 and agent.tries == 0
    feed(agent, K2_SCRIPT)
    agent.observe(Feedback(0, 7, 0, -1.0, 1, truncated=True))
    assert agent.ml[0, 0] == 1 and agent.ml[1, 1] == 2 and agent.ml[2, 1] == 0
    return agent


def _episode_1(agent):
    """Episode 1 from s0 = 2: a0 = 1, a1 = 0, a2 = 1, a3 = 1; s1 = s2 = 2, s3 = 0, s4 = 1.
    Returns ŝ at each n = 0..4 and whether the model changed before n = 4."""
    script = [(1, -1.0, 2), (0, -1.0, 2), (1, -1.0, 0), (1, -1.0, 1)]
    agent.observe(Feedback(1, 0, NO_ACTION, 0.0, 2))
    before = model(agent)
    seen, changed = [agent.predicted_state(0)], False
    for n, (a, r, s) in enumerate(script, start=1):
        agent.observe(Feedback(1, n, a, r, s))
        if n < 4:
            changed |= model(agent) != before
        seen.append(agent.predicted_state(n))
    return seen, changed, model(agent) != before


def test_default_acts_at_s_n_until_k_plus_2_then_rolls_out():
    seen, changed, after = _episode_1(_k2_model(False))
    # n = 0..3 < k+2: s_n itself; n = 4: ŝ6 = Predict(s4=1, {a2=1, a3=1}) = ml(ml(1,1)=2, 1) = 0
    assert seen == [2, 2, 2, 0, 0]
    assert not changed and after  # learning resumes at n = 4: (0, a1=0) -> 1


def test_early_predict_rolls_out_from_step_0_through_the_actions_sent_so_far():
    seen, changed, after = _episode_1(_k2_model(True))
    # n=0: nothing sent, s0 = 2; n=1: ml(2, a0=1) = 0; n=2: ml(ml(2,1)=0, a1=0) = 1;
    # n=3: {a1=0, a2=1} from s3=0: ml(ml(0,0)=1, 1) = 2; n=4: as the default, 0
    assert seen == [2, 0, 1, 2, 0]
    assert not changed and after  # what it learns is the default's


def test_nothing_is_memorized_before_k_plus_2():
    """k = 3 (learning from n = 5), both modes: the model is untouched at n = 1..4, and
    n = 5 memorizes (s4, a1) -> s5 only."""
    for early in (False, True):
        agent = make(k=3, n_states=4, early_predict=early)
        agent.observe(Feedback(0, 0, NO_ACTION, 0.0, 0))
        blank = model(agent)
        for n, (a, s) in enumerate([(1, 0), (0, 1), (1, 2), (1, 3)], start=1):
            props = agent.observe(Feedback(0, n, a, -1.0, s))
            assert model(agent) == blank, (early, n)
            assert props[0].confidence == 0.0 and agent.plans == 1  # no replan either
        agent.observe(Feedback(0, 5, 0, -2.0, 1))
        assert agent.tries == 1 and agent.visits.sum() == 1
        assert agent.visits[3, 0] == 1 and agent.counts[3, 0, 1] == 1  # (s4=3, a1=0) -> 1
        assert agent.reward_sum[3, 0] == -2.0


def test_no_proposal_at_the_end_of_an_episode():
    agent = make()
    out = feed(agent, [(1, -1.0, 1, False), (1, -1.0, 2, True)])
    assert out[-1] == [] and len(out[1]) == 1


def test_without_the_terminal_update_the_last_step_teaches_nothing():
    """--no-terminal-update on equal terms with dSARSA(λ)k: the transition into the
    terminal state and the terminal state itself are not learned; with it (the default)
    both are."""
    script = [WARM, (1, -1.0, 1, False), (1, -1.0, 2, True)]  # n = 3 ends in s = 2
    on = make(n_states=3)
    off = MbsRmax(3, 2, 0, 0.5, 3, 1, 1.0, generator(0, "slave", 0), terminal_update=False)
    feed(on, script)
    feed(off, script)
    assert on.visits[1, 1] == 1 and on.terminal[2]  # learned at the last step
    assert off.visits[1, 1] == 0 and not off.terminal[2]  # nothing at the last step
    assert off.visits[0, 1] == 1 and on.visits[0, 1] == 1  # the step before: both
