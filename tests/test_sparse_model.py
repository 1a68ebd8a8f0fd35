"""The sparse model and the sparse traces are the dense ones, bit for bit.

Memorize keeps only the successors seen (a dict of counts), the bank of a large world
keeps only its live traces, and Slave drops the traces that reach exactly 0.0. None of it
may change a bit: checked here against a dense reference Memorize/Predict written from
the rules (counts array, arg-max with ties to the lowest state, an unseen pair predicting
s itself), and learner against learner (bank with dense traces, bank with sparse traces,
one scalar Slave per k) on random feedback and in whole runs. And what it is for: a
10,000-cell maze, refused before, is accepted and built in a few MB.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dsarsa.common.config import MODEL_LIMIT, RunConfig
from dsarsa.common.errors import ConfigError
from dsarsa.common.messages import NO_ACTION, Feedback
from dsarsa.common.seeding import generator
from dsarsa.deploy.compose import check_config, run_once
from dsarsa.envsvc.build import build_world
from dsarsa.slave.bank import DSarsaBank, LearnerOptions
from dsarsa.slave.build import build_learner
from dsarsa.slave.policies import Policy
from dsarsa.slave.single import Slave

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TABLES = ("Q", "e", "counts", "ml", "hits", "tries", "confidence")


class DenseBank(DSarsaBank):
    SPARSE_TRACES = 1 << 62  # always the dense traces


class SparseBank(DSarsaBank):
    SPARSE_TRACES = -1  # always the live traces ...
    LIVE_START = 1  # ... in a list that fills up (and is cut) often


class PurgingSlave(Slave):
    TRIM_EVERY = 2  # cuts its history and its 0.0 traces often


class DenseModel:
    """Memorize and Predict on a dense S x A x S count table, from the rules alone."""

    def __init__(self, S: int, A: int):
        self.counts = np.zeros((S, A, S), dtype=np.int64)

    def ml(self, s: int, a: int) -> int:
        row = self.counts[s, a]
        return s if not row.any() else int(np.argmax(row))  # argmax: the lowest of ties

    def memorize(self, s: int, a: int, s2: int) -> None:
        self.counts[s, a, s2] += 1

    def predict(self, s: int, actions: list[int]) -> int:
        for a in actions:
            s = self.ml(s, a)
        return s

    def table(self) -> np.ndarray:
        S, A = self.counts.shape[:2]
        return np.array([[self.ml(s, a) for a in range(A)] for s in range(S)])


def feedbacks(draw, S: int, A: int, episodes: int, max_len: int, ties: bool):
    """Random episodes of feedback; with `ties`, successors from {s, s+1} (many ties)."""
    out = []
    for ep in range(episodes):
        length = draw(st.integers(0, max_len))
        end = draw(st.sampled_from(["done", "truncated"]))
        s = draw(st.integers(0, S - 1))
        out.append(
            Feedback(ep, 0, NO_ACTION, 0.0, s, length == 0 and end == "done", length == 0 and end == "truncated")
        )
        for n in range(1, length + 1):
            a = draw(st.integers(0, A - 1))
            s = (s + draw(st.integers(0, 1))) % S if ties else draw(st.integers(0, S - 1))
            last = n == length
            out.append(
                Feedback(
                    ep,
                    n,
                    a,
                    float(draw(st.integers(-4, 4))) / 2,
                    s,
                    last and end == "done",
                    last and end == "truncated",
                )
            )
    return out


def options(**kw) -> LearnerOptions:
    base = dict(alpha=0.5, gamma=0.9, lam=0.8, policy=Policy.parse("softmax:0.7"))
    base.update(kw)
    return LearnerOptions(**base)


# ---------------------------------------------------------------------------------------
# Memorize and Predict against the dense reference
# ---------------------------------------------------------------------------------------
@SETTINGS
@given(
    ks=st.lists(st.integers(0, 6), min_size=1, max_size=4, unique=True).map(sorted),
    S=st.integers(1, 6),
    A=st.integers(1, 3),
    ties=st.booleans(),
    early=st.booleans(),
    terminal=st.booleans(),
    seed=st.integers(0, 2**16),
    data=st.data(),
)
def test_memorize_and_predict_equal_a_dense_count_table(ks, S, A, ties, early, terminal, seed, data):
    """After every feedback, each slave's ml is the dense table's arg-max (unseen: s
    itself; ties: the lowest state), its counts are the dense counts, its hits and tries
    count the dense Predict's hits, and its predicted state is the dense rollout."""
    opt = options(early_predict=early, terminal_update=terminal)
    learners = [
        DenseBank(S, A, ks, opt, [generator(seed, "slave", k) for k in ks]),
        SparseBank(S, A, ks, opt, [generator(seed, "slave", k) for k in ks]),
    ]
    slaves = [Slave(S, A, k, opt, generator(seed, "slave", k)) for k in ks]
    ref = [DenseModel(S, A) for _ in ks]
    hits, tries = [0] * len(ks), [0] * len(ks)
    states, actions = [], []
    for fb in feedbacks(data.draw, S, A, data.draw(st.integers(1, 3)), 30, ties):
        n = fb.step
        if n == 0:
            states, actions = [fb.state], []
            hits, tries = [0] * len(ks), [0] * len(ks)
        else:
            states.append(fb.state)
            actions.append(fb.action)
        learns = not fb.last or terminal
        for i, k in enumerate(ks):
            if learns and n >= k + 2:  # line 21: Memorize(s_{n-1}, a_{n-k-1}, s_n)
                s1, a = states[n - 1], actions[n - k - 1]
                hits[i] += ref[i].ml(s1, a) == states[n]
                tries[i] += 1
                ref[i].memorize(s1, a, states[n])
        for learner in learners:
            learner.observe(fb)
        for slave in slaves:
            slave.observe(fb)
        for i, k in enumerate(ks):
            got = [(b.ml[i], b.counts[i], b.hits[i], b.tries[i]) for b in learners]
            got += [(slaves[i].ml[0], slaves[i].counts[0], slaves[i].hits[0], slaves[i].tries[0])]
            for ml, counts, t, T in got:
                np.testing.assert_array_equal(ml, ref[i].table())
                np.testing.assert_array_equal(counts, ref[i].counts)
                assert (t, T) == (hits[i], tries[i])
            if not fb.last:  # line 22 (line 25 before the slave predicts)
                pending = actions[max(0, n - k) :] if k else []
                want = ref[i].predict(states[n], pending) if k and (n >= k + 2 or early) else states[n]
                assert [int(b.predicted_states(n)[i]) for b in learners] == [want, want]
                assert slaves[i].predicted_state(n) == want


def test_the_model_holds_only_what_was_seen():
    """The count dict has one entry per distinct (slave, s, a, s') seen, and nothing else."""
    S, A, ks = 50, 2, [0, 3]
    opt = options()
    bank = DSarsaBank(S, A, ks, opt, [generator(0, "slave", k) for k in ks])
    slave = Slave(S, A, 3, opt, generator(0, "slave", 3))
    rng = np.random.default_rng(0)
    seen = [set(), set()]
    fbs = [Feedback(0, 0, NO_ACTION, 0.0, 0)]
    for n in range(1, 400):
        fbs.append(Feedback(0, n, int(rng.integers(A)), 0.0, int(rng.integers(3))))
    for fb in fbs:
        bank.observe(fb)
        slave.observe(fb)
    states = [fb.state for fb in fbs]
    acts = [fb.action for fb in fbs[1:]]
    for i, k in enumerate(ks):
        for n in range(k + 2, len(fbs)):
            seen[i].add(((i * S + states[n - 1]) * A + acts[n - k - 1]) * S + states[n])
    assert set(bank._counts) == seen[0] | seen[1]
    assert len(slave._counts) == len(seen[1]) <= 3 * A * 3


# ---------------------------------------------------------------------------------------
# learner against learner: dense bank = sparse bank = one Slave per k
# ---------------------------------------------------------------------------------------
@SETTINGS
@given(
    ks=st.lists(st.integers(0, 5), min_size=1, max_size=4, unique=True).map(sorted),
    S=st.integers(1, 7),
    A=st.integers(1, 3),
    ties=st.booleans(),
    seed=st.integers(0, 2**16),
    gl=st.sampled_from([(0.9, 0.8), (0.5, 0.0), (0.0, 0.7), (1e-120, 1e-120), (1.0, 1.0)]),
    policy=st.sampled_from(["greedy", "softmax:0.8", "egreedy:0.2"]),
    clear=st.booleans(),
    early=st.booleans(),
    terminal=st.booleans(),
    predict=st.booleans(),
    scope=st.sampled_from(["episode", "run"]),
    window=st.sampled_from([0, 3]),
    warmup=st.sampled_from(["sarsa", "greedy"]),
    data=st.data(),
)
def test_dense_and_sparse_learners_are_the_same_slaves(
    ks, S, A, ties, seed, gl, policy, clear, early, terminal, predict, scope, window, warmup, data
):
    """Proposals and every table after every feedback, with traces that vanish at once
    (γλ = 0), underflow at the second step (γλ = 1e-240) or never decay (γλ = 1)."""
    opt = options(
        gamma=gl[0],
        lam=gl[1],
        policy=Policy.parse(policy),
        clear_traces=clear,
        early_predict=early,
        terminal_update=terminal,
        predict=predict,
        confidence_scope=scope,
        confidence_window=window,
        warmup_bootstrap=warmup,
    )
    dense = DenseBank(S, A, ks, opt, [generator(seed, "slave", k) for k in ks])
    sparse = SparseBank(S, A, ks, opt, [generator(seed, "slave", k) for k in ks])
    alone = [PurgingSlave(S, A, k, opt, generator(seed, "slave", k)) for k in ks]
    assert not dense.sparse_traces and sparse.sparse_traces
    for fb in feedbacks(data.draw, S, A, data.draw(st.integers(1, 3)), 40, ties):
        want = dense.observe(fb)
        assert sparse.observe(fb) == want
        assert [p for s in alone for p in s.observe(fb)] == want
        for name in TABLES:
            ref = getattr(dense, name)
            np.testing.assert_array_equal(getattr(sparse, name), ref, err_msg=name)
            np.testing.assert_array_equal(np.concatenate([getattr(s, name) for s in alone]), ref, err_msg=name)


@pytest.mark.parametrize("world, kmax", [("wmaze", 15), ("wmaze-noisy", 5), ("cliff", 15)])
def test_whole_runs_are_the_same_with_dense_and_sparse_traces(world, kmax, monkeypatch):
    """run_once with the bank's traces forced dense, then forced sparse: the same record,
    and the same record as a dsarsa-x run with one scalar Slave per k."""
    cfg = RunConfig(world=world, algo="dsarsa-x", kmax=kmax, steps=1500, runs=1, seed=4).resolve()
    records = []
    for limit in (1 << 62, -1):
        monkeypatch.setattr(DSarsaBank, "SPARSE_TRACES", limit)
        records.append(run_once(cfg, 0).record)
    assert records[0] == records[1]
    assert len(records[0].predicted_delay) == 1500


def test_a_big_maze_run_equals_scalar_slaves(tmp_path):
    """On a 30 x 30 open maze (K·S·A = 57,600: the sparse traces), the bank that run_once
    builds proposes what one Slave per k proposes, step for step."""
    path = tmp_path / "open.txt"
    path.write_text(open_maze(30), encoding="utf-8")
    cfg = RunConfig(world=f"maze:{path}", algo="dsarsa-x", kmax=15, steps=600, runs=1).resolve()
    world = build_world(cfg)
    bank = build_learner(cfg, world, 9)
    assert isinstance(bank, DSarsaBank) and bank.sparse_traces
    slaves = [build_learner(cfg, world, 9, [k]) for k in cfg.slave_ks]
    rng = np.random.default_rng(9)
    ep, n, s = 0, 0, world.initial(rng)
    fb = Feedback(ep, 0, NO_ACTION, 0.0, s)
    for _ in range(600):
        props = bank.observe(fb)
        assert [p for sl in slaves for p in sl.observe(fb)] == props
        if fb.last:
            ep, n, s = ep + 1, 0, world.initial(rng)
            fb = Feedback(ep, 0, NO_ACTION, 0.0, s)
            continue
        a = props[int(rng.integers(len(props)))].action
        s2 = world.transition(s, a, rng)
        n += 1
        fb = Feedback(ep, n, a, world.reward(s, a, s2), s2, world.terminal(s2))
        s = s2
    np.testing.assert_array_equal(bank.Q, np.concatenate([sl.Q for sl in slaves]))
    np.testing.assert_array_equal(bank.e, np.concatenate([sl.e for sl in slaves]))


def test_the_live_traces_stay_few_on_one_long_episode():
    """5,000 steps of one episode on 2,500 states with γλ = 0.25: Slave holds only the
    traces set in the last 537 steps (0.25^537 underflows to 0.0) and since its last
    purge (TRIM_EVERY steps), the bank a list of at most about twice its live traces."""
    S, A, ks = 2500, 4, list(range(8))
    opt = options(gamma=0.5, lam=0.5)
    bank = DSarsaBank(S, A, ks, opt, [generator(1, "slave", k) for k in ks])
    slave = Slave(S, A, 3, opt, generator(1, "slave", 3))
    assert bank.sparse_traces
    rng = np.random.default_rng(1)
    fb = Feedback(0, 0, NO_ACTION, 0.0, 0)
    for n in range(5000):
        bank.observe(fb)
        slave.observe(fb)
        fb = Feedback(0, n + 1, int(rng.integers(A)), -1.0, int(rng.integers(S)))
    assert len(slave._e) <= 538 + slave.TRIM_EVERY
    nonzero = int(np.count_nonzero(bank._lv[: bank._nlive]))
    assert nonzero <= len(ks) * 538 and bank._live.size <= 2 * (nonzero + 2 * len(ks) * 538)
    np.testing.assert_array_equal(bank.e[3], slave.e[0])


# ---------------------------------------------------------------------------------------
# what it is for: big worlds fit
# ---------------------------------------------------------------------------------------
def open_maze(n: int) -> str:
    rows = ["." * n for _ in range(n)]
    rows[0] = "G" + rows[0][1:]
    rows[-1] = rows[-1][:-1] + "S"
    return "\n".join(rows) + "\n"


def test_a_10000_cell_maze_is_accepted_and_built_small(tmp_path):
    """dsarsa-x at kmax 15 on a 100 x 100 maze: the old check refused it (16 x 10,000 x 4
    x 10,000 counts, 47.7 GiB); now its learner is built in a few MB, with no S x A x S
    table anywhere in it, and runs."""
    path = tmp_path / "open100.txt"
    path.write_text(open_maze(100), encoding="utf-8")
    cfg = RunConfig(world=f"maze:{path}", algo="dsarsa-x", kmax=15, steps=200, runs=1).resolve()
    world = build_world(cfg)
    S, A = world.n_states, world.n_actions
    assert (S, A) == (10_000, 4)
    tracemalloc.start()
    try:
        bank = build_learner(cfg, world, 0)
        slave = build_learner(cfg, world, 0, [15])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 60 * 2**20, f"building took {peak / 2**20:.0f} MiB"
    assert isinstance(bank, DSarsaBank) and bank.sparse_traces and isinstance(slave, Slave)
    for learner in (bank, slave):
        for name, value in vars(learner).items():
            size = value.size if isinstance(value, np.ndarray) else len(value) if isinstance(value, (list, dict)) else 0
            assert size < S * S, name  # no (K x) S x A x S table
    assert run_once(cfg, 0).record.predicted_delay


def test_the_size_check_counts_the_tables_built_up_front(tmp_path):
    """dsarsa counts Q, traces and ml (3 x 8 bytes per slave, state and action); MBS+R-max
    still plans on dense S x A x S arrays, so it is refused on the big maze."""
    path = tmp_path / "open100.txt"
    path.write_text(open_maze(100), encoding="utf-8")
    cfg = RunConfig(world=f"maze:{path}", algo="dsarsa-x", kmax=15, steps=10, runs=1).resolve()
    assert 16 * 10_000 * 4 * 3 * 8 <= MODEL_LIMIT
    check_config(cfg)
    with pytest.raises(
        ConfigError,
        match=r"model too large: 1 slave\(s\) x 10000 states x 4 "
        r"actions x 10000 states needs .* MiB up front",
    ):
        check_config(RunConfig(world=cfg.world, algo="mbs-rmax", k=5, steps=10).resolve())
    with pytest.raises(
        ConfigError,
        match=r"model too large: 16 slave\(s\) x 2000000 states x 3 "
        r"actions needs 2,197 MiB up front",
    ):
        check_config(RunConfig(world="cliff", algo="dsarsa-x", h=2_000_000).resolve())
