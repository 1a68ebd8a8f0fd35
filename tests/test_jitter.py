"""dSARSA(λ)R and its arrival chain (slave/jitter.py, slave/arrivals.py), by hand.

Every expected number was worked out on paper from the rules in the modules' docstrings:
command i arrives at A_i = max(i + d_i, A_{i-1}), each step applies the newest arrived
command and holds it; the learner sees c_j, the newest command applied at step j.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from dsarsa.common.config import RunConfig
from dsarsa.common.messages import NO_ACK, NO_ACTION, Feedback
from dsarsa.common.wire import Keys, Start, encode
from dsarsa.deploy.compose import run_once
from dsarsa.slave.arrivals import AckTracker, DelayEstimate, Tables, arrival_outcomes
from dsarsa.slave.bank import LearnerOptions
from dsarsa.slave.jitter import DSarsaR
from dsarsa.slave.policies import Policy
from dsarsa.slave.service import SlaveService
from tests.conftest import Outbox


def learner(n_states=3, n_actions=2, kmax=4, acks=True, **told) -> DSarsaR:
    opt = LearnerOptions(alpha=0.5, gamma=0.5, lam=0.5, policy=Policy.parse("greedy"))
    return DSarsaR(n_states, n_actions, kmax, opt, np.random.Generator(np.random.PCG64(0)), acks, **told)


def test_the_estimate_of_exact_delays_is_their_frequency():
    est = DelayEstimate(6)
    for d in (3, 3, 5, 4):
        est.add(d, d)
    assert est.fit() == pytest.approx([0, 0, 0, 0.5, 0.25, 0.25, 0], abs=1e-12)


def test_a_censored_delay_goes_where_the_exact_ones_make_it_likely():
    """Exact 3, exact 5, and one known only to be <= 4: the likelihood p3 · p5 · P(d <= 4)
    is largest with all mass on 3 and 5, and p3² p5 with p3 + p5 = 1 peaks at p3 = 2/3."""
    est = DelayEstimate(6)
    est.add(3, 3)
    est.add(5, 5)
    est.add(0, 4)
    assert est.fit() == pytest.approx([0, 0, 0, 2 / 3, 0, 1 / 3, 0], abs=1e-6)


def test_before_any_arrival_the_estimate_is_uniform_over_the_bound():
    assert DelayEstimate(4).pmf() == pytest.approx([0.2] * 5)


def test_the_tracker_records_the_watched_command_exactly_and_the_others_as_censored():
    """Nothing until step 5, where commands 0..2 arrive together: 0 was watched from step
    0, so d_0 = 5; 1 and 2 only have d <= 4 and d <= 3. Then 3 is watched, arriving at 7:
    d_3 = 4 exactly."""
    est = DelayEstimate(8)
    tracker = AckTracker(est)
    for j in range(5):
        tracker.step(j, -1)
    tracker.step(5, 2)
    tracker.step(6, 2)
    tracker.step(7, 3)
    seen = {(int(lo), int(hi)): int(n) for (lo, hi), n in np.ndenumerate(est.counts) if n}
    assert seen == {(5, 5): 1, (0, 4): 1, (0, 3): 1, (4, 4): 1}
    with pytest.raises(ValueError, match="older"):
        tracker.step(8, 2)


def test_one_step_of_the_chain_by_hand():
    """p = (0, 1/2, 1/2). At step 1 with nothing arrived, command 0 (age 1) arrives with
    hazard p1 / P(d >= 1) = 1/2, and command 1 (age 0) cannot come with it."""
    tables = Tables(np.array([0.0, 0.5, 0.5]))
    assert tables.step(1, -1, 1) == ([(-1, 0.5), (0, 0.5)], 0.0)
    # At step 2, command 0 (age 2) is certain, and 1 comes with it with P(d <= 1) = 1/2.
    assert tables.step(2, -1, 2) == ([(0, 0.5), (1, 0.5)], 0.0)
    # Holds after arriving at age 1: d_{t+1} >= 1, so h = d_{t+1} = 1 or 2, each 1/2.
    assert tables.holds[1] == [(1, 0.5), (2, 0.5)] and tables.holds[2] == [(1, 1.0)]


def test_a_chain_step_depends_only_on_the_ages_so_its_moves_are_kept_as_offsets():
    """moves(j - c, last - c) is step(j, c, last) with each command written as its offset
    from c, for every c, and asking again returns what was kept."""
    tables = Tables(np.array([0.05, 0.1, 0.2, 0.3, 0.25, 0.1]))
    for c in (-1, 0, 3, 17):
        for age in range(0, 9):
            for span in range(1, 8):
                moves, beyond = tables.step(c + age, c, c + span)
                assert tables.moves(age, span) == ([(i - c, w) for i, w in moves], beyond)
    assert tables.moves(4, 3) is tables.moves(4, 3)


def plain_outcomes(tables: Tables, t: int, newest: int, s: int, act, roll):
    """The chain of arrival_outcomes written plainly: each step's moves asked of step(),
    each successor asked of roll, nothing kept between them."""
    states, out, overtaken, j = {(newest, s): 1.0}, {}, 0.0, t
    while states:
        nxt: dict = {}
        for (c, x), pr in sorted(states.items()):
            moves, beyond = tables.step(j, c, t)
            overtaken += pr * beyond
            for c2, w in moves:
                key = (j, x) if c2 == t else (c2, roll(x, act(c2) if c2 >= 0 else None))
                target = out if c2 == t else nxt
                target[key] = target.get(key, 0.0) + pr * w
        states, j = nxt, j + 1
    return [(w, j, x) for (j, x), w in sorted(out.items())], overtaken


def plain_values(r: DSarsaR, t: int) -> list[float]:
    """values() written plainly: every hold value computed for every outcome, kmax + 1 long."""
    tables, A = r.delays.tables(), r.n_actions
    newest = max(r.tracker.newest, t - 1 - r.kmax)
    outcomes, _ = plain_outcomes(tables, t, newest, r._states[t], r._actions.__getitem__, r._roll)
    total = sum(w for w, _, _ in outcomes)
    if total <= 0.0:
        return r.Q[r._states[t] * A : r._states[t] * A + A]
    V = [0.0] * A
    for w, j, x in outcomes:
        for a in range(A):
            chain, v = r._hold_values(x, a, r.kmax + 1), 0.0
            for h, ph in tables.holds[j - t]:
                v += ph * chain[h]
            V[a] += w * v
    return [v / total for v in V]


@pytest.mark.parametrize("seed", range(6))
def test_the_chain_and_the_values_are_bit_for_bit_their_plain_forms(seed):
    """On random delay estimates, states, commands and models, arrival_outcomes and values()
    give exactly (==, not approximately) what the plain forms above give."""
    rng = np.random.default_rng(seed)
    kmax, S, A = int(rng.integers(2, 8)), int(rng.integers(2, 9)), int(rng.integers(2, 4))
    for _ in range(20):
        p = rng.random(kmax + 1) * (rng.random(kmax + 1) < 0.7)
        p = p / p.sum() if p.sum() > 0 else np.full(kmax + 1, 1.0 / (kmax + 1))
        tables = Tables(p)
        t = int(rng.integers(0, 3 * kmax))
        newest = int(rng.integers(max(-1, t - 1 - kmax), t))
        acts = rng.integers(0, A, size=t).tolist()
        ml = rng.integers(0, S, size=S * A).tolist()

        def roll(x, a, ml=ml):
            return x if a is None else ml[x * A + a]

        s0 = int(rng.integers(0, S))
        for _ in range(2):  # the second time, from the moves tables keeps
            assert arrival_outcomes(tables, t, newest, s0, acts.__getitem__, roll) == plain_outcomes(
                tables, t, newest, s0, acts.__getitem__, roll
            )
    r, c = learner(n_states=S, n_actions=A, kmax=kmax), -1
    r.observe(Feedback(0, 0, NO_ACTION, 0.0, 0))
    for n in range(1, 300):  # random steps, the newest applied command moving on at random
        c = max(min(n - 1, c + int(rng.integers(0, 3))), n - 1 - kmax)
        fb = Feedback(0, n, int(rng.integers(0, A)), float(rng.random()), int(rng.integers(0, S)), ack=c)
        r.observe(fb)
        assert r.values(n) == plain_values(r, n)


def test_where_and_when_a_command_takes_effect_by_hand():
    """p = (0, 1/2, 1/2), t = 1, nothing arrived by step 0, the state at step 1 is 0, every
    command's action adds 1 to the state and the prefill leaves it.

    Step 1: command 0 arrives (1/2, the state becomes 1) or not (1/2, it stays 0).
    Step 2: from "none", 0 arrives surely and command 1 with it (1/2): A_1 = 2 at state 0
    (1/4); else 0 applies (1/4, to state 1). From "0", 1 arrives (1/2): A_1 = 2 at state 1
    (1/4); else 0 again (1/4, to state 2).
    Step 3: 1 arrives surely, and 2 with it with P(d <= 1) = 1/2 (overtaken: 1/4 in all);
    else A_1 = 3 at state 1 (1/8) or 2 (1/8)."""
    out, overtaken = arrival_outcomes(
        Tables(np.array([0.0, 0.5, 0.5])), 1, -1, 0, lambda i: 1, lambda x, a: x if a is None else x + a
    )
    assert out == [(0.25, 2, 0), (0.25, 2, 1), (0.125, 3, 1), (0.125, 3, 2)]
    assert overtaken == 0.25


def feed(r: DSarsaR, script):
    """One episode: s_0, then (executed a_{n-1}, r_n, s_n, ack_n) per step."""
    s0, *steps = script
    out = [r.observe(Feedback(0, 0, NO_ACTION, 0.0, s0))]
    for n, (a, rew, s, ack) in enumerate(steps, start=1):
        out.append(r.observe(Feedback(0, n, a, rew, s, ack=ack)))
    return out


SCRIPT = [
    0,
    (1, 1.0, 1, NO_ACK),  # step 0 applied the prefill
    (0, 2.0, 2, 0),  # step 1 applied command 0 (action 1)
    (1, 0.5, 0, 0),  # step 2 held command 0
    (1, 1.0, 1, 1),  # step 3 applied command 1 (action 0), though a_3 = 1 was sent
]


def test_sarsa_lambda_learns_the_applied_actions_at_the_true_states_by_hand():
    """α = γ = λ = 1/2. Step 2: b_1 = 1, but b_0 is the prefill: no update. Step 3
    (b_2 = 1): δ = r_2 + γ Q(s_2, b_2) - Q(s_1, b_1) = 2, e(1,1) = 1, Q(1,1) = 1. Step 4
    (b_3 = 0): δ = r_3 + γ Q(s_3, b_3) - Q(s_2, b_2) = 0.5, e(1,1) = 0.25, e(2,1) = 1:
    Q(2,1) = 0.25, Q(1,1) = 1 + 0.5 · 0.5 · 0.25 = 1.0625."""
    r = learner()
    feed(r, SCRIPT)
    assert r.Q == [0.0, 0.0, 0.0, 1.0625, 0.0, 0.25]


def test_the_model_learns_the_applied_actions_and_the_delays_their_acks_show():
    r = learner()
    feed(r, SCRIPT)
    assert r.ml == [1, 0, 1, 2, 2, 0]  # (0,0)->1 (applied, not the sent a_3 = 1), (1,1)->2, (2,1)->0
    assert r.visits == [1, 0, 0, 1, 0, 1] and r.rsum == [1.0, 0.0, 0.0, 2.0, 0.0, 0.5]
    # command 0: watched from step 0, first applied at step 1 (d = 1); command 1 at 3 (d = 2)
    assert r.delays.counts[1, 1] == 1 and r.delays.counts[2, 2] == 1 and r.delays.seen == 2
    assert (r.hits, r.tries) == (0, 3)  # every pair was new: ml predicted s itself


def test_the_value_of_holding_an_action_by_hand():
    """After the script: holding 1 from state 1 for h = 1: Q(1,1) = 1.0625; h = 2:
    R̂(1,1) + γ Q(2,1) = 2 + 0.125; h = 3: 2 + γ R̂(2,1) + γ² Q(0,1) = 2.25. Holding 1 from
    state 0, a pair never seen: every hold bootstraps on Q(0,1) = 0."""
    r = learner()
    feed(r, SCRIPT)
    assert r._hold_values(1, 1, 3) == [0.0, 1.0625, 2.125, 2.25]
    assert r._hold_values(0, 1, 3) == [0.0, 0.0, 0.0, 0.0]


def test_the_told_diagnostic_acts_on_the_one_outcome_it_is_told():
    """Told that command 4 (sent at step 4) arrives at 5 and command 5 at 7, with commands 2
    and 3 in flight to 5 (overtaken by 4): the state rolls through the held command 1 at
    step 4 (state 1 -> ml(1, 0) = 1), and command 4 is held 2 steps."""
    arrivals = {2: 5, 3: 5, 4: 5, 5: 7}
    r = learner(told=lambda t: arrivals if t == 4 else {i: i + 1 for i in range(t + 2)})
    feed(r, SCRIPT)  # ends at step 4, in state 1, command 1 the newest applied
    # holding 0 from state 1: (1, 0) never seen, Q(1, 0) = 0; holding 1 two steps: 2.125
    assert r.values(4) == [0.0, 2.125]


@pytest.mark.parametrize("ack", [5, -2, 0])
def test_an_ack_outside_the_commands_that_could_have_been_applied_is_refused(ack):
    """After the script the newest applied command is 1: at step 5 the ack must be in 1..4."""
    r = learner()
    feed(r, SCRIPT)
    with pytest.raises(ValueError, match="ack"):
        r.observe(Feedback(0, 5, 0, 1.0, 1, ack=ack))


def test_dsarsa_r_runs_in_process_with_and_without_acks_and_is_reproducible():
    base = RunConfig(world="cliff", delay="3-7", algo="dsarsa-r", kmax=8, steps=400, runs=1)
    for ack in (True, False):
        cfg = RunConfig(**{**base.to_dict(), "ack": ack}).resolve()
        a, b = run_once(cfg, 0), run_once(cfg, 0)
        assert a.record.step_rewards == b.record.step_rewards and len(a.record.step_rewards) == 400
        assert set(a.record.predicted_delay) == {8}  # its one slave, named by its bound


def test_a_slave_drops_an_ack_no_honest_link_sends_and_learns_the_next_feedback_as_if_none_came():
    """A well-formed Feedback whose ack goes back to a command older than one applied (a
    lie only a stolen master bundle could put on the bus) is dropped and counted as
    refused; the learner learns nothing from it and answers the true next step."""
    keys, out = Keys("t-1"), Outbox("t-1")
    slave = SlaveService(10, keys, out, logging.getLogger("test-jitter"))
    cfg = RunConfig(world="cliff", delay="3-7", algo="dsarsa-r", kmax=10, ack=True, steps=50).to_dict()
    slave.handle(keys.start, encode("t-1", 0, Start(7, cfg, (10, 3, 10.0))))
    honest = [Feedback(0, 0, NO_ACTION, 0.0, 0)] + [Feedback(0, n, 1, 1.0, 0, ack=max(n - 4, -1)) for n in range(1, 8)]
    for fb in honest:
        slave.handle(keys.feedback, encode("t-1", 0, fb))
    before = (list(slave.learner.Q), slave.learner.tracker.newest, slave.learner._n)
    sent = len(out.sent)
    slave.handle(keys.feedback, encode("t-1", 0, Feedback(0, 8, 1, 1.0, 0, ack=1)))  # 3 was applied already
    assert slave.drop.counts == {"refused": 1} and len(out.sent) == sent
    assert (list(slave.learner.Q), slave.learner.tracker.newest, slave.learner._n) == before
    slave.handle(keys.feedback, encode("t-1", 0, Feedback(0, 8, 1, 1.0, 0, ack=4)))
    assert [m.body.step for _, m in out.sent[sent:]] == [8]


def test_an_endless_episode_keeps_a_bounded_history_and_a_trimmed_step_cannot_be_read():
    """5,000 steps of one episode, command n-3 applied at each step n: the learner keeps
    no more than twice kmax + 4 steps of each list, and a step it no longer keeps raises."""
    r = learner(kmax=4)
    feed(r, [0] + [(n % 2, 1.0, n % 3, max(n - 3, -1) if n > 3 else NO_ACK) for n in range(1, 5001)])
    for kept in (r._states, r._actions, r._applied, r._rewards):
        assert len(kept.items) < 2 * (4 + 4) and len(kept) >= 5000
    assert r._states[5000] == 5000 % 3
    with pytest.raises(IndexError, match="no longer kept"):
        r._states[100]


def test_a_feed_that_stops_acknowledging_costs_the_same_per_decision_however_long_it_runs(monkeypatch):
    """Acks until step 10, then NO_ACK for ever (a lie, or a delay past the bound): the
    newest acknowledged command falls ever further back, but one decision reads the chain
    for the last kmax + 1 commands only, at step 60 as at step 600."""
    calls = []
    real = Tables.arrived
    monkeypatch.setattr(Tables, "arrived", lambda self, age: calls.append(age) or real(self, age))
    monkeypatch.setattr(Tables, "moves", lambda self, age, span: self.step(age, 0, span))  # every chain step counted

    def cost(steps: int) -> int:
        r = learner(kmax=4)
        feed(r, [0] + [(1, 1.0, 0, n - 3 if 3 < n <= 10 else NO_ACK) for n in range(1, steps)])
        calls.clear()
        r.values(steps - 1)
        return len(calls)

    assert cost(60) == cost(600) > 0
