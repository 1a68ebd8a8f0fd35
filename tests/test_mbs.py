"""MBS+R-max (Walsh et al. 2007): known pairs, optimism, T-step value iteration, rollout.

Hand computations with γ = 0.5 and horizon T = 3. An unknown pair is worth the R-max
value of T steps of R_max: R_max (1 + γ + γ²).
"""

from __future__ import annotations

import numpy as np

from dsarsa.common.messages import NO_ACTION, Feedback
from dsarsa.common.seeding import generator
from dsarsa.slave.mbs import MbsRmax


def make(k=0, k1=1, r_max=1.0, n_states=3, n_actions=2, horizon=3, gamma=0.5, seed=0):
    return MbsRmax(n_states, n_actions, k, gamma, horizon, k1, r_max,
                   generator(seed, "slave", k))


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
    np.testing.assert_allclose(agent.Q, np.full((3, 2), 6.0))     # 4 + 0.5*4


def test_value_iteration_on_a_chain_with_a_terminal_state():
    agent = make(k1=1, r_max=1.0)
    feed(agent, [(1, -1.0, 1, False)])
    # (0,1) -> 1 with r = -1 is known (K1 = 1).
    # iter 1: Q(0,1) = -1 + 0.5*V0(1) = -1 + 0 = -1;        V1 = [1, 1, 1]
    # iter 2: Q(0,1) = -1 + 0.5*1 = -0.5, unknown 1.5;      V2 = [1.5, 1.5, 1.5]
    # iter 3: Q(0,1) = -1 + 0.5*1.5 = -0.25, unknown 1.75
    np.testing.assert_allclose(agent.Q, [[1.75, -0.25], [1.75, 1.75], [1.75, 1.75]])
    agent = make(k1=1, r_max=1.0)
    feed(agent, [(1, -1.0, 1, False), (1, -1.0, 2, True)])
    # now (1,1) -> 2 (terminal, V = 0) with r = -1 is known too.
    # iter 1: Q(0,1) = -1, Q(1,1) = -1 + 0.5*0 = -1;  V1 = [1, 1, 0]
    # iter 2: Q(0,1) = -1 + 0.5*V1(1) = -0.5, Q(1,1) = -1 + 0.5*V1(2) = -1;
    #         unknown 1.5;  V2 = [1.5, 1.5, 0]
    # iter 3: Q(0,1) = -1 + 0.5*1.5 = -0.25, Q(1,1) = -1, unknown 1.75
    np.testing.assert_allclose(agent.Q, [[1.75, -0.25], [1.75, -1.0], [1.75, 1.75]])


def test_a_pair_becomes_known_after_k1_visits_and_its_model_is_then_frozen():
    agent = make(k1=2, r_max=1.0)
    feed(agent, [(1, -1.0, 1, False)])            # (0,1) -> 1, visit 1 of 2
    assert agent.visits[0, 1] == 1
    np.testing.assert_allclose(agent.Q, np.full((3, 2), 1.75))    # still unknown
    agent = make(k1=2, r_max=1.0)
    feed(agent, [(1, -1.0, 1, False),             # (0,1) -> 1, r = -1
                 (0, -1.0, 0, False),             # (1,0) -> 0 (visit 1 of 2)
                 (1, -3.0, 2, False)])            # (0,1) -> 2, r = -3: known now
    # P(1|0,1) = P(2|0,1) = 0.5, R(0,1) = (-1 - 3)/2 = -2
    # iter 1: Q(0,1) = -2 + 0 = -2;                  V1 = [1, 1, 1]
    # iter 2: Q(0,1) = -2 + 0.5*(0.5*1 + 0.5*1) = -1.5;   V2 = [1.5]*3
    # iter 3: Q(0,1) = -2 + 0.5*1.5 = -1.25
    expected = [[1.75, -1.25], [1.75, 1.75], [1.75, 1.75]]
    np.testing.assert_allclose(agent.Q, expected)
    assert agent.ml[0, 1] == 1                     # tie 1:1 -> lowest index
    # a third visit (with another outcome and reward) changes nothing: R-max freezes it
    agent.observe(Feedback(0, 4, 0, -1.0, 0))     # (2,0) -> 0
    agent.observe(Feedback(0, 5, 1, -9.0, 0))     # (0,1) -> 0, r = -9
    assert agent.visits[0, 1] == 2 and list(agent.counts[0, 1]) == [0, 1, 1]
    assert agent.reward_sum[0, 1] == -4.0
    np.testing.assert_allclose(agent.Q, expected)


def test_model_learns_from_the_k_delayed_action():
    agent = make(k=1, k1=1, r_max=0.0)
    feed(agent, [(1, -1.0, 0, False),             # n=1: nothing has been applied yet
                 (0, -1.0, 1, False),             # n=2: (s1=0, a0=1) -> 1
                 (1, -1.0, 0, False)])            # n=3: (s2=1, a1=0) -> 0
    assert agent.visits.sum() == 2
    assert agent.visits[0, 1] == 1 and agent.visits[1, 0] == 1
    assert agent.ml[0, 1] == 1 and agent.ml[1, 0] == 0


def _rollout_action(last_action):
    """k = 1, R_max = 0. After n=3 the known pairs are (0,1) -> 1 and (1,0) -> 0, r = -1:
    Q(0,1) = -1 + 0.5*V(1) = -1 and Q(1,0) = -1 + 0.5*V(0) = -1 (V = 0 elsewhere), so
    Q = [[0, -1], [-1, 0], [0, 0]]: greedy is 0 in state 0 and 1 in state 1."""
    agent = make(k=1, k1=1, r_max=0.0)
    out = feed(agent, [(1, -1.0, 0, False), (0, -1.0, 1, False),
                       (last_action, -1.0, 0, False)])
    np.testing.assert_allclose(agent.Q, [[0, -1], [-1, 0], [0, 0]])
    return out[-1][0].action


def test_action_is_greedy_at_the_state_rolled_through_the_pending_action():
    # n=3, s3 = 0, pending a2 = 1: ŝ4 = ml(0, 1) = 1 -> greedy at state 1 is action 1
    assert _rollout_action(1) == 1
    # pending a2 = 0: ŝ4 = ml(0, 0) unseen -> 0 -> greedy at state 0 is action 0
    assert _rollout_action(0) == 0


def test_no_proposal_at_the_end_of_an_episode():
    agent = make()
    out = feed(agent, [(1, -1.0, 1, False), (1, -1.0, 2, True)])
    assert out[-1] == [] and len(out[1]) == 1
