"""Invariants, checked with hypothesis against independent reference models.

(a) dSARSA(λ)k with k = 0 is textbook Sarsa(λ) (replacing traces that clear the other
    actions of the state, Sutton & Barto 1998), action for action and Q for Q.
(b) the delay line applies the action sent k steps earlier, with each prefill.
(c) a delay schedule applies the k it names from the (global) step it names.
(d) a whole run is a function of its seed.
(e) a bank of slaves k = 0..K is K+1 banks of one, and the kernel interpreted on Python
    lists is the kernel compiled on numpy arrays, bit for bit (slave/kernel.py's `select`
    included, against the vectorised Policy.select).
(f) the master takes a most confident proposal; ties are uniform and use its own Generator.
(g) warmup_bootstrap="greedy" equals a reference bank whose line 18 bootstraps on
    max_a Q(s_{n-1}, a) in the warm-up.
"""

from __future__ import annotations

import functools
import random
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dsarsa.common.config import RunConfig
from dsarsa.common.errors import ConfigError
from dsarsa.common.messages import NO_ACTION, Command, Feedback, Proposal
from dsarsa.common.seeding import generator
from dsarsa.deploy import compose
from dsarsa.deploy.compose import run_once
from dsarsa.envsvc.core import EnvCore
from dsarsa.envsvc.delayline import DelayLine, DelaySchedule
from dsarsa.envsvc.worlds import Slippery, parse_maze
from dsarsa.master.choice import Master
from dsarsa.slave import kernel
from dsarsa.slave.bank import POLICY_CODES, DSarsaBank, LearnerOptions
from dsarsa.slave.build import build_learner
from dsarsa.slave.compiled import load
from dsarsa.slave.policies import Policy, UniformStream
from tests.conftest import MODES, NUMBA

FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

policies = st.one_of(
    st.just("greedy"),
    st.floats(0.0, 3.0).map(lambda b: f"softmax:{b:.3f}"),
    st.floats(0.0, 1.0).map(lambda e: f"egreedy:{e:.3f}"),
)


@st.composite
def small_worlds(draw):
    """A random small maze (or a chain, one row), optionally slippery."""
    h = draw(st.integers(1, 3))
    w = draw(st.integers(2, 5))
    cells = [draw(st.sampled_from("..#")) for _ in range(h * w)]
    g = draw(st.integers(0, h * w - 1))
    cells[g] = "G"
    text = "\n".join("".join(cells[r * w : (r + 1) * w]) for r in range(h))
    try:
        maze = parse_maze(text)
    except ConfigError:
        maze = parse_maze(text.replace("#", "."))
    slip = draw(st.sampled_from([0.0, 0.0, 0.3]))
    return Slippery(maze, slip) if slip else maze


# ---------------------------------------------------------------------------------------
# (a) k = 0 is Sarsa(λ)
# ---------------------------------------------------------------------------------------
def textbook_sarsa_lambda(world, alpha, gamma, lam, policy, seed, episodes, max_steps):
    """Sutton & Barto (1998) Fig. 7.11, replacing traces with clearing, written from the
    book: choose a' in s', δ = r + γQ(s',a') - Q(s,a) (δ = r - Q(s,a) into a terminal s'),
    e(s,·) <- 0, e(s,a) <- 1, Q += αδe, e *= γλ. A truncated episode stops without a
    last update (there is no a' to bootstrap from)."""
    Q = np.zeros((world.n_states, world.n_actions))
    uniforms = UniformStream([generator(seed, "slave", 0)])
    world_rng = generator(seed, "world")
    actions = []

    def choose(s):
        return int(policy.select(Q[s][None, :], uniforms.next())[0])

    for _ in range(episodes):
        e = np.zeros_like(Q)
        s = world.initial(world_rng)
        a = choose(s)
        for t in range(max_steps):
            actions.append(a)
            s2 = world.transition(s, a, world_rng)
            r = world.reward(s, a, s2)
            terminal = world.terminal(s2)
            if terminal:
                target = r
            elif t + 1 >= max_steps:
                break
            else:
                a2 = choose(s2)
                target = r + gamma * Q[s2, a2]
            delta = target - Q[s, a]
            e[s, :] = 0.0
            e[s, a] = 1.0
            Q += alpha * delta * e
            e *= gamma * lam
            if terminal:
                break
            s, a = s2, a2
    return actions, Q


def bank_k0(world, options, seed, episodes, max_steps, compiled):
    bank = DSarsaBank(world.n_states, world.n_actions, [0], options, [generator(seed, "slave", 0)], compiled=compiled)
    world_rng = generator(seed, "world")
    actions = []
    for ep in range(episodes):
        s = world.initial(world_rng)
        props = bank.observe(Feedback(ep, 0, NO_ACTION, 0.0, s))
        n = 0
        while props:
            a = props[0].action
            actions.append(a)
            s2 = world.transition(s, a, world_rng)
            r = world.reward(s, a, s2)
            n += 1
            done = world.terminal(s2)
            props = bank.observe(Feedback(ep, n, a, r, s2, done, (not done) and n >= max_steps))
            s = s2
    return actions, bank.Q[0].copy()


@FAST
@given(
    world=small_worlds(),
    alpha=st.floats(0.01, 1.0),
    gamma=st.floats(0.0, 1.0),
    lam=st.floats(0.0, 1.0),
    policy=policies,
    seed=st.integers(0, 2**16),
    episodes=st.integers(1, 3),
    max_steps=st.integers(1, 40),
)
def test_k0_is_sarsa_lambda(world, alpha, gamma, lam, policy, seed, episodes, max_steps):
    pol = Policy.parse(policy)
    opt = LearnerOptions(alpha=alpha, gamma=gamma, lam=lam, policy=pol)
    ref_actions, ref_q = textbook_sarsa_lambda(world, alpha, gamma, lam, pol, seed, episodes, max_steps)
    for compiled in (True, False):
        got_actions, got_q = bank_k0(world, opt, seed, episodes, max_steps, compiled)
        assert got_actions == ref_actions
        np.testing.assert_allclose(got_q, ref_q, rtol=1e-12, atol=1e-12)


def test_k0_is_sarsa_lambda_on_a_long_noisy_cliff_run():
    """One endless episode, many times the bank's ring of H steps long and past the first
    sizes of its live-trace list and count table (paper 5.2.2 settings)."""
    from dsarsa.envsvc.build import make_world

    world = make_world("cliff-noisy")
    pol = Policy.parse("softmax:0.5")
    opt = LearnerOptions(alpha=0.05, gamma=0.2, lam=0.4, policy=pol)
    ref_actions, ref_q = textbook_sarsa_lambda(world, 0.05, 0.2, 0.4, pol, 3, 1, 2500)
    for compiled in (True, False):
        got_actions, got_q = bank_k0(world, opt, 3, 1, 2500, compiled)
        assert len(got_actions) == 2500 and got_actions == ref_actions
        np.testing.assert_allclose(got_q, ref_q, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------
# (b) the delay line
# ---------------------------------------------------------------------------------------
prefills = st.one_of(st.just("hold"), st.just("random"), st.integers(0, 3))


@FAST
@given(
    k=st.integers(0, 6),
    prefill=prefills,
    seed=st.integers(0, 2**16),
    lengths=st.lists(st.integers(0, 15), min_size=1, max_size=3),
    data=st.data(),
)
def test_delay_line_applies_the_action_sent_k_steps_earlier(k, prefill, seed, lengths, data):
    n_actions = 4
    line = DelayLine(DelaySchedule.parse(k), prefill, n_actions, generator(seed, "delay"))
    replay = generator(seed, "delay")  # what a random prefill must draw, in order
    g = 0
    for length in lengths:
        line.reset()
        sent = data.draw(st.lists(st.integers(0, n_actions - 1), min_size=length, max_size=length))
        for n, a in enumerate(sent):
            applied, sent_step = line.send(a, n, g)
            g += 1
            if n >= k:
                assert (applied, sent_step) == (sent[n - k], n - k)
            elif prefill == "hold":
                assert (applied, sent_step) == (None, None)
            elif prefill == "random":
                assert (applied, sent_step) == (int(replay.integers(n_actions)), None)
            else:
                assert (applied, sent_step) == (prefill, None)


# ---------------------------------------------------------------------------------------
# (c) a delay schedule
# ---------------------------------------------------------------------------------------
def test_delay_schedule_parse_and_lookup():
    s = DelaySchedule.parse("5@0,2@1500")
    assert [s.at(g) for g in (0, 1, 1499, 1500, 10**6)] == [5, 5, 5, 2, 2]
    assert s.initial == 5 and s.max_delay == 5 and str(s) == "5@0,2@1500"
    for bad in ("2@5", "3@0,1@0", "3@0,1@9,2@4", "-1", "x@0", "1@-3"):
        with pytest.raises(ConfigError):
            DelaySchedule.parse(bad)


@st.composite
def schedules(draw):
    n = draw(st.integers(1, 3))
    steps = sorted(draw(st.sets(st.integers(1, 30), min_size=n - 1, max_size=n - 1)))
    ks = draw(st.lists(st.integers(0, 5), min_size=n, max_size=n))
    return ",".join(f"{k}@{at}" for k, at in zip(ks, [0] + steps))


@FAST
@given(
    text=schedules(),
    prefill=st.one_of(st.just("hold"), st.integers(0, 2)),
    lengths=st.lists(st.integers(1, 25), min_size=1, max_size=3),
    data=st.data(),
)
def test_delay_schedule_applies_its_k_from_its_step(text, prefill, lengths, data):
    sched = DelaySchedule.parse(text)
    entries = [(int(p.split("@")[1]), int(p.split("@")[0])) for p in text.split(",")]

    def k_at(g):  # independent reading of "K@STEP"
        return [k for first, k in entries if first <= g][-1]

    line = DelayLine(sched, prefill, 3, generator(0, "delay"))
    fill = None if prefill == "hold" else prefill
    g = 0
    for length in lengths:
        line.reset()
        sent = data.draw(st.lists(st.integers(0, 2), min_size=length, max_size=length))
        ks = []
        for n, a in enumerate(sent):
            ks.append(k_at(g))
            applied, sent_step = line.send(a, n, g)
            g += 1
            # the latest command of this episode that was due at step n
            due = [m for m in range(n + 1) if m + ks[m] == n]
            if due:
                assert (applied, sent_step) == (sent[due[-1]], due[-1])
            else:
                assert (applied, sent_step) == (fill, None)


def test_env_core_measures_each_scheduled_delay():
    from dsarsa.envsvc.worlds import Cliff

    env = EnvCore(Cliff(h=4), DelaySchedule.parse("3@0,1@6"), "hold", generator(0, "world"), generator(0, "delay"))
    env.reset(0)
    for n in range(10):
        env.step(Command(0, n, 2))
    # steps 0-2: prefill; 3-5: sent at 0-2 with k=3; step 6: sent at 3 (k=3 then);
    # step 7: sent at 6 with k=1 (replacing the one sent at 4); 8, 9: k=1
    assert env.lags == [-1, -1, -1, 3, 3, 3, 3, 1, 1, 1]


# ---------------------------------------------------------------------------------------
# (d) a run is a function of its seed
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("algo,extra", [("dsarsa-x", dict(kmax=3)), ("dsarsa-k", {}), ("mbs-rmax", {})])
def test_run_once_is_deterministic_given_the_seed(algo, extra):
    cfg = RunConfig(
        world="wmaze-noisy", delay="2", algo=algo, episodes=3, max_steps=150, runs=1, seed=11, **extra
    ).resolve()
    np.random.seed(1)
    random.seed(1)
    a = run_once(cfg, 0)
    np.random.seed(2)  # the global RNGs must not matter
    random.seed(2)
    np.random.random(17)
    b = run_once(cfg, 0)
    assert a.as_json(cfg) == b.as_json(cfg)
    assert a.lags == b.lags
    assert a.record.step_rewards == b.record.step_rewards
    c = run_once(replace(cfg, seed=12), 0)
    assert (c.as_json(cfg)["episode_lengths"], c.lags) != (a.as_json(cfg)["episode_lengths"], a.lags)


# ---------------------------------------------------------------------------------------
# (e) a bank of K+1 slaves is K+1 banks of one; the interpreted kernel is the compiled one
# ---------------------------------------------------------------------------------------
TABLES = ("Q", "e", "counts", "ml", "hits", "tries", "confidence")


def same_bits(got, want, what):
    """`got` and `want` hold the same values bit for bit (dtype and shape included)."""
    got, want = np.asarray(got), np.asarray(want)
    assert (got.dtype, got.shape) == (want.dtype, want.shape), what
    assert got.tobytes() == want.tobytes(), (what, got, want)


def same_proposals(got, want, what):
    """Equal proposals, their confidences bit for bit and both of the types the wire sends."""
    assert got == want, what
    for a, b in zip(got, want, strict=True):
        assert type(a.action) is type(b.action) is int, what
        assert type(a.confidence) is type(b.confidence) is float, what
        assert a.confidence.hex() == b.confidence.hex(), what


@FAST
@given(
    K=st.integers(0, 4),
    policy=policies,
    seed=st.integers(0, 2**16),
    scope=st.sampled_from(["episode", "run"]),
    early=st.booleans(),
    terminal=st.booleans(),
    window=st.sampled_from([0, 0, 3]),
    clear=st.booleans(),
    warmup=st.sampled_from(["sarsa", "greedy"]),
    data=st.data(),
)
@pytest.mark.parametrize("stacked_compiled", MODES)
def test_stacked_bank_equals_separate_banks(
    stacked_compiled, K, policy, seed, scope, early, terminal, window, clear, warmup, data
):
    """A bank of k = 0..K against K+1 banks of one in the other mode (each slave's ring is
    the size its own bank needs, so the slaves also read their history at other offsets)."""
    S, A = 4, 3
    opt = LearnerOptions(
        alpha=0.7,
        gamma=0.6,
        lam=0.5,
        policy=Policy.parse(policy),
        confidence_scope=scope,
        confidence_window=window,
        early_predict=early,
        terminal_update=terminal,
        clear_traces=clear,
        warmup_bootstrap=warmup,
    )
    ks = list(range(K + 1))
    stacked = DSarsaBank(S, A, ks, opt, [generator(seed, "slave", k) for k in ks], compiled=stacked_compiled)
    alone = [DSarsaBank(S, A, [k], opt, [generator(seed, "slave", k)], compiled=not stacked_compiled) for k in ks]
    episodes = data.draw(st.lists(st.integers(0, 14), min_size=1, max_size=3))
    for ep, length in enumerate(episodes):
        end = data.draw(st.sampled_from(["done", "truncated"]))
        s = data.draw(st.integers(0, S - 1))
        fbs = [Feedback(ep, 0, NO_ACTION, 0.0, s, length == 0 and end == "done", length == 0 and end == "truncated")]
        for n in range(1, length + 1):
            last = n == length
            fbs.append(
                Feedback(
                    ep,
                    n,
                    data.draw(st.integers(0, A - 1)),
                    float(data.draw(st.integers(-3, 3))),
                    data.draw(st.integers(0, S - 1)),
                    last and end == "done",
                    last and end == "truncated",
                )
            )
        for fb in fbs:
            together = stacked.observe(fb)
            apart = [p for b in alone for p in b.observe(fb)]
            assert together == apart
            for i, b in enumerate(alone):
                np.testing.assert_array_equal(stacked.Q[i], b.Q[0])
                np.testing.assert_array_equal(stacked.e[i], b.e[0])
                np.testing.assert_array_equal(stacked.counts[i], b.counts[0])
                np.testing.assert_array_equal(stacked.ml[i], b.ml[0])
                assert stacked.confidence[i] == b.confidence[0]
            assert stacked.predicted_states(fb.step).tolist() == [int(b.predicted_states(fb.step)[0]) for b in alone]


@pytest.mark.skipif(not NUMBA, reason="numba is not importable: there is no compiled kernel to compare")
@FAST
@given(
    ks=st.lists(st.integers(0, 7), min_size=1, max_size=4, unique=True).map(sorted),
    policy=policies,
    seed=st.integers(0, 2**16),
    gl=st.sampled_from([(0.9, 0.7), (0.5, 0.0), (1e-120, 1e-120), (1.0, 1.0)]),
    predict=st.booleans(),
    scope=st.sampled_from(["episode", "run"]),
    early=st.booleans(),
    terminal=st.booleans(),
    clear=st.booleans(),
    window=st.sampled_from([0, 0, 1, 4]),
    warmup=st.sampled_from(["sarsa", "greedy"]),
    data=st.data(),
)
def test_interpreted_kernel_equals_compiled_kernel(
    ks, policy, seed, gl, predict, scope, early, terminal, clear, window, warmup, data
):
    """DSarsaBank(compiled=False) (the kernel on Python lists) and DSarsaBank(compiled=True)
    (the kernel compiled by numba on numpy arrays) give the same proposals, confidences and
    tables, bit for bit, after every feedback (float rewards, long episodes, banks of
    several slaves, traces that vanish or underflow at once or never decay)."""
    S, A = 5, 3
    opt = LearnerOptions(
        alpha=0.35,
        gamma=gl[0],
        lam=gl[1],
        policy=Policy.parse(policy),
        predict=predict,
        confidence_scope=scope,
        early_predict=early,
        terminal_update=terminal,
        clear_traces=clear,
        confidence_window=window,
        warmup_bootstrap=warmup,
    )
    interpreted = DSarsaBank(S, A, ks, opt, [generator(seed, "slave", k) for k in ks], compiled=False)
    compiled = DSarsaBank(S, A, ks, opt, [generator(seed, "slave", k) for k in ks], compiled=True)
    assert compiled.compiled and not interpreted.compiled
    rng = np.random.default_rng(seed)
    for ep, length in enumerate(data.draw(st.lists(st.integers(0, 60), min_size=1, max_size=3))):
        fbs = [Feedback(ep, 0, NO_ACTION, 0.0, int(rng.integers(S)), length == 0)]
        fbs += [
            Feedback(
                ep,
                n,
                int(rng.integers(A)),
                float(rng.normal(0, 2)),
                int(rng.integers(S)),
                n == length and ep % 2 == 0,
                n == length and ep % 2 == 1,
            )
            for n in range(1, length + 1)
        ]
        for fb in fbs:
            same_proposals(interpreted.observe(fb), compiled.observe(fb), (ep, fb.step))
            for name in TABLES:
                same_bits(getattr(interpreted, name), getattr(compiled, name), name)
            same_bits(interpreted.predicted_states(fb.step), compiled.predicted_states(fb.step), "predicted")
            assert (interpreted.model_size, interpreted.live_traces) == (compiled.model_size, compiled.live_traces)


@pytest.mark.skipif(not NUMBA, reason="numba is not importable: there is no compiled kernel to compare")
@pytest.mark.parametrize(
    "world, algo, extra",
    [
        ("wmaze", "dsarsa-x", dict(kmax=15)),
        ("wmaze-noisy", "dsarsa-x", dict(kmax=5, confidence_window=50)),
        ("cliff-noisy", "dsarsa-x", dict(kmax=15, policy="egreedy:0.1")),
        ("cliff", "dsarsa", {}),
        ("wmaze", "dsarsa-k", dict(early_predict=True)),
    ],
)
def test_whole_runs_are_the_same_interpreted_and_compiled(world, algo, extra, monkeypatch):
    """run_once with the run's learner compiled, then interpreted: the same record."""
    cfg = RunConfig(world=world, delay="5", algo=algo, steps=1500, runs=1, seed=4, **extra).resolve()
    built = []

    def build(*args, compiled, **kw):
        built.append(build_learner(*args, compiled=compiled, **kw))
        return built[-1]

    records = []
    for mode in (True, False):
        monkeypatch.setattr(compose, "build_learner", functools.partial(build, compiled=mode))
        records.append(run_once(cfg, 0).record)
    assert [b.compiled for b in built] == [True, False]
    assert records[0] == records[1]
    assert len(records[0].step_rewards) == 1500


def _kernel_select(policy):
    """kernel.select as a function of (row, u0, u1), three ways: interpreted on a Python
    list, interpreted on a numpy array and compiled on a numpy array; each reads the row
    at an offset into a buffer whose other entries would win any selection they entered,
    and keeps softmax's cumulative weights at an offset into its scratch."""
    code, param = POLICY_CODES[policy.kind], float(policy.param)
    fast = load()

    def run(row, u0, u1):
        A = len(row)
        buf = [1e9, -1e9, *row, 1e9]
        got = [
            kernel.select(buf, 2, A, code, param, u0, u1, [0.0] * (A + 3), 3),
            kernel.select(np.array(buf), 2, A, code, param, u0, u1, np.zeros(A + 3), 3),
        ]
        if fast is not None:
            got.append(fast.select(np.array(buf), 2, A, code, param, u0, u1, np.zeros(A + 3), 3))
        return got

    return run


def test_kernel_select_equals_the_vectorised_policy():
    """kernel.select on a row (a Python list, a numpy array; interpreted and compiled) is
    Policy.select on that row, with ties, extremes of u and one to six actions."""
    rng = np.random.default_rng(3)
    edges = [0.0, 0.5, 1.0 - 2.0**-53]
    for text in ("greedy", "softmax:0.2", "softmax:7", "softmax:0", "egreedy:0.3", "egreedy:1"):
        policy = Policy.parse(text)
        select = _kernel_select(policy)
        for _ in range(3000):
            A = int(rng.integers(1, 7))
            q = rng.choice([-1.5, 0.0, 0.25, 3.0], size=A) if rng.random() < 0.5 else rng.normal(0, 30, A)
            u = rng.random((1, 2))
            if rng.random() < 0.1:
                u[0] = rng.choice(edges, size=2)
            want = int(policy.select(q[None, :], u)[0])
            got = select(q.tolist(), float(u[0, 0]), float(u[0, 1]))
            assert got == [want] * len(got), (text, q, u, got)
            assert all(type(a) is int for a in got), (text, got)


# ---------------------------------------------------------------------------------------
# (f) the master
# ---------------------------------------------------------------------------------------
@given(confs=st.lists(st.sampled_from([0.0, 0.25, 0.5, 1.0]), min_size=1, max_size=8), seed=st.integers(0, 2**16))
@settings(max_examples=80, deadline=None)
def test_master_picks_a_maximum_confidence_proposal(confs, seed):
    props = [Proposal(0, 3, k, 10 + k, c) for k, c in enumerate(confs)]
    chosen = Master(generator(seed, "master")).choose(props)
    assert chosen.confidence == max(confs)
    assert chosen in props


def test_master_tie_breaking_is_uniform():
    master = Master(generator(5, "master"))
    props = [
        Proposal(0, 0, 0, 0, 0.5),
        Proposal(0, 0, 1, 1, 0.9),
        Proposal(0, 0, 2, 2, 0.1),
        Proposal(0, 0, 3, 3, 0.9),
        Proposal(0, 0, 4, 4, 0.9),
    ]
    draws = 6000
    counts = {1: 0, 3: 0, 4: 0}
    for _ in range(draws):
        counts[master.choose(props).k] += 1
    expected = draws / 3
    chi2 = sum((c - expected) ** 2 / expected for c in counts.values())
    assert chi2 < 18.4  # chi-square, 2 degrees of freedom, p = 1e-4


def test_master_draws_depend_only_on_its_own_generator():
    props = [Proposal(0, 0, k, k, 1.0 if k % 2 else 0.5) for k in range(6)]  # k=1,3,5 tie
    rng_props = np.random.Generator(np.random.PCG64(99))

    def picks(seed_global, master_seed=7):
        np.random.seed(seed_global)
        random.seed(seed_global)
        m = Master(generator(master_seed, "master"))
        out = []
        for _ in range(200):
            order = list(props)
            rng_props.shuffle(order)  # arrival order must not matter
            out.append(m.choose(order).k)
        return out

    a, b = picks(1), picks(2)
    assert a == b
    assert set(a) == {1, 3, 5}
    assert picks(1, master_seed=8) != a  # ... and it is that Generator that decides


# ---------------------------------------------------------------------------------------
# (g) the warm-up counterfactual: the option equals a reference, bit for bit
# ---------------------------------------------------------------------------------------
class GreedyBootstrapBank(DSarsaBank):
    """The reference: an interpreted bank of one slave with the paper's rule, whose
    `observe` runs the kernel with `kernel._learn` wrapped: in the warm-up updates
    (k+2 <= n < 2k+3) the wrapper sets Q(s_{n-1}, a_{n-k-1}) to max_a Q(s_{n-1}, a)
    around the paper's `_learn`, so that line 18 bootstraps on that maximum, then adds
    back held - best (the update's own change is kept). It reads s_{n-1} and a_{n-k-1}
    from a history of its own, kept from the feedback; `warm` counts the wrapped updates."""

    PAPER_LEARN = staticmethod(kernel._learn)

    def __init__(self, S, A, k, options, rng):
        assert options.warmup_bootstrap == "sarsa"
        super().__init__(S, A, [k], options, [rng], compiled=False)
        self.k, self.states, self.actions, self.warm = k, [], [], 0

    def _learn(self, Q, ml, pos, live, lv, lsl, hk, hv, st, fs, n):
        k, A = self.k, self.n_actions
        if not (k + 2 <= n < 2 * k + 3):
            return self.PAPER_LEARN(Q, ml, pos, live, lv, lsl, hk, hv, st, fs, n)
        self.warm += 1
        row = self.states[n - 1] * A
        at = row + self.actions[n - k - 1]
        held, best = Q[at], max(Q[row : row + A])
        Q[at] = best
        self.PAPER_LEARN(Q, ml, pos, live, lv, lsl, hk, hv, st, fs, n)
        Q[at] += held - best

    def observe(self, fb):
        if fb.step == 0:
            self.states, self.actions = [], []
        else:
            self.actions.append(fb.action)
        self.states.append(fb.state)
        warm = self.warm
        kernel._learn = self._learn  # what the interpreted kernel's observe calls
        try:
            out = super().observe(fb)
        finally:
            kernel._learn = self.PAPER_LEARN
        k, n = self.k, fb.step
        learns = not fb.last or self.opt.terminal_update
        assert self.warm == warm + (learns and k + 2 <= n < 2 * k + 3), "the wrapped _learn did not run"
        return out


@pytest.mark.parametrize("k", [2, 5])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_greedy_warmup_bootstrap_equals_the_diagnostic_reference(k, seed):
    """wmaze, delay k (hold), 25 episodes of at most 120 steps, the reference's actions
    executed: DSarsaBank([k]) with warmup_bootstrap="greedy", interpreted and compiled,
    gives the reference's proposals and Q bit for bit, and differs from the paper's rule."""
    from dsarsa.envsvc.build import make_world

    world = make_world("wmaze")
    S, A = world.n_states, world.n_actions
    paper = LearnerOptions(alpha=1.0, gamma=0.5, lam=0.5, policy=Policy.parse("greedy"))
    greedy = replace(paper, warmup_bootstrap="greedy")
    ref = GreedyBootstrapBank(S, A, k, paper, generator(seed, "slave", k))
    learners = [DSarsaBank(S, A, [k], greedy, [generator(seed, "slave", k)], compiled=c) for c in (False, True)]
    sarsa = DSarsaBank(S, A, [k], paper, [generator(seed, "slave", k)], compiled=False)
    env = EnvCore(
        world, DelaySchedule.parse(str(k)), "hold", generator(seed, "world"), generator(seed, "delay"), max_steps=120
    )
    differs = False
    for ep in range(25):
        obs = env.reset(ep)
        fb = Feedback(ep, 0, NO_ACTION, 0.0, obs.state, obs.done, obs.truncated)
        while True:
            want = ref.observe(fb)
            for learner in learners:
                assert learner.observe(fb) == want, (learner.compiled, ep, fb.step)
                np.testing.assert_array_equal(learner.Q, ref.Q)
            sarsa.observe(fb)
            differs |= not np.array_equal(sarsa.Q, ref.Q)
            if not want:
                break
            obs = env.step(Command(ep, fb.step, want[0].action))
            fb = Feedback(ep, obs.step, want[0].action, obs.reward, obs.state, obs.done, obs.truncated)
    assert ref.warm >= 25  # the window is met (about k + 1 updates an episode) ...
    assert differs  # ... and it changed Q: the test has teeth


def test_warmup_bootstrap_is_validated():
    with pytest.raises(ConfigError, match="warmup_bootstrap.*'sarsa'.*'greedy'.*'max'"):
        LearnerOptions(alpha=0.5, gamma=0.5, lam=0.5, policy=Policy.parse("greedy"), warmup_bootstrap="max")


# ---------------------------------------------------------------------------------------
# The action policies π (the k = 0 check above shares them, so they are checked here)
# ---------------------------------------------------------------------------------------
def _policy_frequencies(text, q_row, draws=30000, seed=4):
    q = np.tile(np.asarray(q_row, dtype=float), (draws, 1))
    u = generator(seed, "slave", 0).random((draws, 2))
    picks = Policy.parse(text).select(q, u)
    return np.bincount(picks, minlength=len(q_row)) / draws


def _close(freq, probs, draws=30000):
    probs = np.asarray(probs)
    tol = 5 * np.sqrt(probs * (1 - probs) / draws) + 1e-12
    assert np.all(np.abs(freq - probs) <= tol), (freq, probs)


def test_greedy_breaks_ties_uniformly():
    _close(_policy_frequencies("greedy", [1, 3, 3, 0, 3]), [0, 1 / 3, 1 / 3, 0, 1 / 3])
    _close(_policy_frequencies("greedy", [-2, -1, -5]), [0, 1, 0])


def test_softmax_follows_the_boltzmann_distribution():
    w = np.exp(np.array([0.0, 1.0, 2.0]))  # β = 1
    _close(_policy_frequencies("softmax:1", [0, 1, 2]), w / w.sum())
    w = np.exp(0.5 * np.array([-10.0, -12.0, -10.0, -11.0]))  # β = 0.5
    _close(_policy_frequencies("softmax:0.5", [-10, -12, -10, -11]), w / w.sum())
    _close(_policy_frequencies("softmax:0", [5, -5, 0]), [1 / 3] * 3)


def test_egreedy_explores_uniformly_with_probability_eps():
    # ε = 0.3 over 3 actions: 0.7 + 0.1 on the greedy one, 0.1 on each other
    _close(_policy_frequencies("egreedy:0.3", [0, 5, 1]), [0.1, 0.8, 0.1])


def test_policy_parse_refuses_bad_text():
    for bad in ("greedy:1", "softmax", "softmax:-1", "egreedy:1.5", "egreedy:x", "boltzmann:1"):
        with pytest.raises(ConfigError):
            Policy.parse(bad)
    assert str(Policy.parse("softmax:0.2")) == "softmax:0.2"
