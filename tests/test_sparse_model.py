"""The sparse model and the live traces are the dense tables, bit for bit.

Memorize keeps only the successors seen (an open-addressing hash of counts), and the bank
keeps only its live traces, in a list that drops the ones that reached exactly 0.0 when it
fills up and grows when it must; the count table grows (and is rehashed) the same way.
None of it may change a bit: checked here against a dense reference Memorize/Predict
written from the rules (counts array, arg-max with ties to the lowest state, an unseen
pair predicting s itself), and learner against learner (a bank that starts with room for
one trace and one count, and so compacts, grows and rehashes often, against one that
starts with room to spare and against one bank of one per k; compiled and interpreted) on
random feedback and in whole runs. And what it is for: a 10,000-cell maze is accepted and
built in a few MB.
"""

from __future__ import annotations

import functools
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dsarsa.common.config import MODEL_LIMIT, RunConfig
from dsarsa.common.errors import ConfigError
from dsarsa.common.messages import NO_ACTION, Feedback
from dsarsa.common.seeding import generator
from dsarsa.deploy import compose
from dsarsa.deploy.compose import check_config, run_once
from dsarsa.envsvc.build import build_world
from dsarsa.slave import kernel
from dsarsa.slave.bank import DSarsaBank, LearnerOptions
from dsarsa.slave.build import build_learner
from dsarsa.slave.compiled import load
from dsarsa.slave.policies import Policy
from tests.conftest import MODES

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TABLES = ("Q", "e", "counts", "ml", "hits", "tries", "confidence")


class TightBank(DSarsaBank):
    """Room for one live trace and one count per slave at first: the live-trace list fills
    up (is compacted, and grows) and the count table is rehashed into a larger one often.
    `room` tallies what each `_make_room` did: compactions, traces they dropped, growths of
    the list and rehashes."""

    LIVE_START = 1
    COUNTS_START = 1

    def __init__(self, *args, **kw):
        self.room = dict(compact=0, dropped=0, grow=0, rehash=0)
        super().__init__(*args, **kw)

    def _make_room(self, need):
        live, size, cap = self.live_traces, len(self._hk), len(self._live)
        super()._make_room(need)
        if need == kernel.NEED_ROOM:
            self.room["compact"] += self.live_traces < live or len(self._live) > cap
            self.room["dropped"] += max(0, live - self.live_traces)
            self.room["grow"] += len(self._live) > cap
            self.room["rehash"] += len(self._hk) > size


class RoomyBank(DSarsaBank):
    """Room to spare: no compaction, growth or rehash in these tests."""

    LIVE_START = 4096
    COUNTS_START = 4096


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
    count the dense Predict's hits, and its predicted state is the dense rollout: for a
    tight and a roomy bank, compiled and interpreted, and a bank of one per k."""
    opt = options(early_predict=early, terminal_update=terminal)
    learners = [
        cls(S, A, ks, opt, [generator(seed, "slave", k) for k in ks], compiled=compiled)
        for cls in (TightBank, RoomyBank)
        for compiled in (True, False)
    ]
    slaves = [DSarsaBank(S, A, [k], opt, [generator(seed, "slave", k)], compiled=False) for k in ks]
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
        tables = []  # per learner: ml, counts, hits, tries and predicted states, per slave
        for learner in learners + slaves:
            learner.observe(fb)
            got = (learner.ml, learner.counts, learner.hits, learner.tries, learner.predicted_states(n))
            tables.append(list(zip(*got, strict=True)))
        stacked, alone = tables[: len(learners)], [t[0] for t in tables[len(learners) :]]
        for i, k in enumerate(ks):
            pending = actions[max(0, n - k) :] if k else []  # line 22 (line 25 before the slave predicts)
            want = ref[i].predict(states[n], pending) if k and (n >= k + 2 or early) else states[n]
            for ml, counts, t, T, predicted in [t[i] for t in stacked] + [alone[i]]:
                np.testing.assert_array_equal(ml, ref[i].table())
                np.testing.assert_array_equal(counts, ref[i].counts)
                assert (t, T) == (hits[i], tries[i])
                assert int(predicted) == want
    for learner in learners + slaves:  # the table holds one key per successor seen
        assert learner.model_size == int(np.count_nonzero(learner.counts))


@pytest.mark.parametrize("compiled", MODES)
def test_the_model_holds_only_what_was_seen(compiled):
    """The count table has one key per distinct (slave, s, a, s') seen, and nothing else;
    its counts are how often each occurs; its size is a few times their number."""
    S, A, ks = 50, 2, [0, 3]
    opt = options()
    bank = DSarsaBank(S, A, ks, opt, [generator(0, "slave", k) for k in ks], compiled=compiled)
    slave = DSarsaBank(S, A, [3], opt, [generator(0, "slave", 3)], compiled=compiled)
    rng = np.random.default_rng(0)
    seen = [{}, {}]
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
            key = ((i * S + states[n - 1]) * A + acts[n - k - 1]) * S + states[n]
            seen[i][key] = seen[i].get(key, 0) + 1
    keys = [int(key) for key in bank._hk if key != kernel.EMPTY]
    assert sorted(keys) == sorted(seen[0] | seen[1])
    assert bank.model_size == len(keys) == len(seen[0]) + len(seen[1])
    flat = bank.counts.ravel()
    assert {int(at): int(flat[at]) for at in np.flatnonzero(flat)} == seen[0] | seen[1]
    assert len(bank._hk) <= 8 * (bank.model_size + len(ks))
    alone = {key - S * A * S: count for key, count in seen[1].items()}  # slave 3 is slave 0 there
    flat = slave.counts.ravel()
    assert {int(at): int(flat[at]) for at in np.flatnonzero(flat)} == alone
    assert slave.model_size == len(seen[1]) <= 3 * A * 3


# ---------------------------------------------------------------------------------------
# learner against learner: a tight bank = a roomy bank = one bank of one per k
# ---------------------------------------------------------------------------------------
@SETTINGS
@given(
    ks=st.lists(st.integers(0, 5), min_size=1, max_size=4, unique=True).map(sorted),
    S=st.integers(1, 7),
    A=st.integers(1, 3),
    ties=st.booleans(),
    seed=st.integers(0, 2**16),
    gl=st.sampled_from([(0.9, 0.8), (0.5, 0.5), (0.5, 0.0), (0.0, 0.7), (1e-120, 1e-120), (1.0, 1.0)]),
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
@pytest.mark.parametrize("compiled", MODES)
def test_room_management_changes_no_bit(
    compiled, ks, S, A, ties, seed, gl, policy, clear, early, terminal, predict, scope, window, warmup, data
):
    """Proposals and every table after every feedback, for a tight bank (compactions,
    growths and rehashes all the time), a roomy one (none) and one tight bank of one per k
    in the other mode, with traces that vanish at once (γλ = 0), underflow at the second
    step (γλ = 1e-240) or never decay (γλ = 1)."""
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
    roomy = RoomyBank(S, A, ks, opt, [generator(seed, "slave", k) for k in ks], compiled=compiled)
    tight = TightBank(S, A, ks, opt, [generator(seed, "slave", k) for k in ks], compiled=compiled)
    alone = [TightBank(S, A, [k], opt, [generator(seed, "slave", k)], compiled=not compiled) for k in ks]
    room = len(roomy._live), len(roomy._hk)
    first = len(tight._hk)
    for fb in feedbacks(data.draw, S, A, data.draw(st.integers(1, 3)), 40, ties):
        want = roomy.observe(fb)
        assert tight.observe(fb) == want
        assert [p for s in alone for p in s.observe(fb)] == want
        for name in TABLES:
            ref = getattr(roomy, name)
            np.testing.assert_array_equal(getattr(tight, name), ref, err_msg=name)
            np.testing.assert_array_equal(np.concatenate([getattr(s, name) for s in alone]), ref, err_msg=name)
    assert (len(roomy._live), len(roomy._hk)) == room  # the roomy bank never made room
    # A step adds at most one count a slave, and asks for room first unless the table holds
    # twice its counts and len(ks) more: at its first size, the step that made the last
    # count would have asked.
    assert tight.room["rehash"] >= (2 * tight.model_size > first)
    assert tight.room["grow"] >= (tight.live_traces > len(ks))


@pytest.mark.parametrize("compiled", MODES)
def test_the_tight_bank_compacts_grows_and_rehashes(compiled):
    """What the comparison above relies on: on one episode of 300 steps with γλ = 0 (every
    trace but the step's own is 0.0), the tight bank drops 0.0 traces at its compactions,
    grows its list and rehashes its counts, and still equals the roomy bank."""
    S, A, ks = 6, 2, [0, 1, 2]
    opt = options(gamma=0.5, lam=0.0)
    banks = [
        cls(S, A, ks, opt, [generator(5, "slave", k) for k in ks], compiled=compiled) for cls in (TightBank, RoomyBank)
    ]
    rng = np.random.default_rng(5)
    fb = Feedback(0, 0, NO_ACTION, 0.0, 0)
    for n in range(300):
        assert banks[0].observe(fb) == banks[1].observe(fb)
        fb = Feedback(0, n + 1, int(rng.integers(A)), float(rng.normal()), int(rng.integers(S)))
    for name in TABLES:
        np.testing.assert_array_equal(getattr(banks[0], name), getattr(banks[1], name), err_msg=name)
    room = banks[0].room
    assert room["compact"] >= 10 and room["dropped"] >= 10 and room["grow"] >= 1 and room["rehash"] >= 3, room
    assert banks[0].live_traces <= len(banks[0]._live) < len(banks[1]._live)


@pytest.mark.parametrize("world, kmax", [("wmaze", 15), ("wmaze-noisy", 5), ("cliff", 15)])
def test_whole_runs_are_the_same_in_a_tight_and_a_roomy_bank(world, kmax, monkeypatch):
    """run_once with the bank's first live-trace list and count table of one entry per
    slave, and of 4,096: the same record as the default bank's, compiled and interpreted."""
    cfg = RunConfig(world=world, algo="dsarsa-x", kmax=kmax, steps=1500, runs=1, seed=4).resolve()
    default = run_once(cfg, 0).record
    assert len(default.predicted_delay) == 1500
    for start in (1, 4096):
        monkeypatch.setattr(DSarsaBank, "LIVE_START", start)
        monkeypatch.setattr(DSarsaBank, "COUNTS_START", start)
        for compiled in (True, False):
            monkeypatch.setattr(compose, "build_learner", functools.partial(build_learner, compiled=compiled))
            assert run_once(cfg, 0).record == default, (start, compiled)


def test_a_big_maze_run_equals_banks_of_one(tmp_path):
    """On a 30 x 30 open maze (K·S·A = 57,600), the compiled bank that run_once builds
    proposes what one interpreted bank of one per k proposes, step for step."""
    path = tmp_path / "open.txt"
    path.write_text(open_maze(30), encoding="utf-8")
    cfg = RunConfig(world=f"maze:{path}", algo="dsarsa-x", kmax=15, steps=600, runs=1).resolve()
    world = build_world(cfg)
    bank = build_learner(cfg, world, 9)
    assert isinstance(bank, DSarsaBank) and bank.compiled == (load() is not None)
    slaves = [build_learner(cfg, world, 9, [k], compiled=False) for k in cfg.slave_ks]
    assert not any(sl.compiled for sl in slaves)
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
    """5,000 steps of one episode on 2,500 states with γλ = 0.25: a trace is 0.0 after 538
    decays (0.25^538 underflows), so each slave holds at most 538 traces that are not 0.0,
    and the list, compacted when it fills up, at most about twice that; for the compiled
    bank of 8 and the interpreted bank of one alike."""
    S, A, ks = 2500, 4, list(range(8))
    opt = options(gamma=0.5, lam=0.5)
    bank = DSarsaBank(S, A, ks, opt, [generator(1, "slave", k) for k in ks])
    slave = DSarsaBank(S, A, [3], opt, [generator(1, "slave", 3)], compiled=False)
    rng = np.random.default_rng(1)
    fb = Feedback(0, 0, NO_ACTION, 0.0, 0)
    for n in range(5000):
        bank.observe(fb)
        slave.observe(fb)
        fb = Feedback(0, n + 1, int(rng.integers(A)), -1.0, int(rng.integers(S)))
    for learner in (bank, slave):
        K = len(learner.ks)
        nonzero = int(np.count_nonzero(learner.e))
        assert 0 < nonzero <= K * 538 and learner.live_traces <= len(learner._live)
        assert len(learner._live) == len(learner._lv) <= max(K * learner.LIVE_START, 2 * (K * 538 + 2 * K))
    np.testing.assert_array_equal(bank.e[3], slave.e[0])
    np.testing.assert_array_equal(bank.Q[3], slave.Q[0])


# ---------------------------------------------------------------------------------------
# what it is for: big worlds fit
# ---------------------------------------------------------------------------------------
def open_maze(n: int) -> str:
    rows = ["." * n for _ in range(n)]
    rows[0] = "G" + rows[0][1:]
    rows[-1] = rows[-1][:-1] + "S"
    return "\n".join(rows) + "\n"


def test_a_10000_cell_maze_is_accepted_and_built_small(tmp_path):
    """dsarsa-x at kmax 15 on a 100 x 100 maze (a dense count table would be 16 x 10,000
    x 4 x 10,000 counts, 47.7 GiB): its learner, compiled, and the interpreted bank of one
    a slave process builds, are built in a few MB, with no S x A x S table anywhere in
    them, and the run runs."""
    path = tmp_path / "open100.txt"
    path.write_text(open_maze(100), encoding="utf-8")
    cfg = RunConfig(world=f"maze:{path}", algo="dsarsa-x", kmax=15, steps=200, runs=1).resolve()
    world = build_world(cfg)
    S, A = world.n_states, world.n_actions
    assert (S, A) == (10_000, 4)
    load()  # numba's import (once per process) is not the learner's memory
    tracemalloc.start()
    try:
        bank = build_learner(cfg, world, 0)
        slave = build_learner(cfg, world, 0, [15], compiled=False)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 60 * 2**20, f"building took {peak / 2**20:.0f} MiB"
    assert isinstance(bank, DSarsaBank) and isinstance(slave, DSarsaBank) and not slave.compiled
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


@pytest.mark.parametrize("compiled", MODES)
@pytest.mark.parametrize("start", [0, 1, 3, 5])
def test_any_counts_start_gives_a_power_of_two_table_and_the_same_bits(start, compiled):
    """The counts table's slots are hash & (size - 1): whatever COUNTS_START is, the table
    is a power of two, keeps growing as one, and the bank learns what a roomy one learns."""
    opt = LearnerOptions(alpha=0.5, gamma=0.9, lam=0.5, policy=Policy.parse("egreedy:0.2"))

    class Start(DSarsaBank):
        COUNTS_START = start

    banks = [
        cls(20, 2, [0, 2], opt, [generator(3, "slave", k) for k in (0, 2)], compiled=compiled)
        for cls in (Start, DSarsaBank)
    ]
    rng = np.random.default_rng(0)
    for n in range(400):
        fb = Feedback(0, n, NO_ACTION if n == 0 else int(rng.integers(2)), -1.0, int(rng.integers(20)))
        got = [list(b.observe(fb)) for b in banks]
        assert got[0] == got[1]
        size = len(banks[0]._hk)
        assert size & (size - 1) == 0 and 2 * banks[0].model_size <= size
    assert np.array_equal(banks[0].counts, banks[1].counts) and np.array_equal(banks[0].Q, banks[1].Q)
