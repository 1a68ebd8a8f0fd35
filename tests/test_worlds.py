"""The worlds of section 5: maze files, the cliff edge, and the slip noise."""

from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import pytest

from dsarsa.common.errors import ConfigError
from dsarsa.common.seeding import generator
from dsarsa.envsvc.build import make_world, wmaze
from dsarsa.envsvc.worlds import Cliff, Slippery, parse_maze

UP, DOWN, RIGHT, LEFT = 0, 1, 2, 3


# ---------------------------------------------------------------------------------------
# Maze files
# ---------------------------------------------------------------------------------------
def test_parse_maze_cells_are_non_walls_in_row_major_order():
    m = parse_maze("..#\n#.G\n")
    # states: (0,0)=0 (0,1)=1 (1,1)=2 (1,2)=3
    assert m.cells == ((0, 0), (0, 1), (1, 1), (1, 2))
    assert m.n_states == 4 and m.n_actions == 4
    assert m.goals == frozenset({3})
    assert m.terminal(3) and not any(m.terminal(s) for s in (0, 1, 2))


def test_maze_moves_and_blocked_moves_stay():
    m = parse_maze("..#\n#.G\n")
    rng = generator(0, "world")
    t = m.transition
    assert t(0, RIGHT, rng) == 1 and t(1, LEFT, rng) == 0
    assert t(1, DOWN, rng) == 2 and t(2, UP, rng) == 1 and t(2, RIGHT, rng) == 3
    assert t(0, UP, rng) == 0  # off the grid
    assert t(0, LEFT, rng) == 0  # off the grid
    assert t(0, DOWN, rng) == 0  # into '#'
    assert t(1, RIGHT, rng) == 1  # into '#'
    assert t(2, LEFT, rng) == 2  # into '#'
    assert t(2, DOWN, rng) == 2  # off the grid
    assert t(2, None, rng) == 2  # a hold


def test_maze_reward_is_minus_one_every_step():
    m = parse_maze("..G")
    assert m.reward(0, RIGHT, 1) == -1.0
    assert m.reward(1, RIGHT, 2) == -1.0  # also the step onto the goal
    assert m.reward(0, LEFT, 0) == -1.0  # also a blocked move
    assert m.reward(0, None, 0) == -1.0  # also a hold: time runs


def test_start_is_uniform_over_free_non_goal_cells_without_s():
    m = parse_maze("...\n.G.")
    assert sorted(m.starts) == [0, 1, 2, 3, 5]
    rng = generator(3, "world")
    draws = np.array([m.initial(rng) for _ in range(5000)])
    freq = np.array([(draws == s).mean() for s in (0, 1, 2, 3, 5)])
    assert not (draws == 4).any()
    assert np.all(np.abs(freq - 0.2) < 0.03)


def test_start_cells_marked_s():
    m = parse_maze("S..\n.GS")
    assert sorted(m.starts) == [0, 5]
    rng = generator(1, "world")
    assert {m.initial(rng) for _ in range(200)} == {0, 5}


def test_maze_episode_ends_on_g_only():
    m = parse_maze(".G.\n.G.")
    assert m.goals == frozenset({1, 4})
    assert [m.terminal(s) for s in range(6)] == [False, True, False, False, True, False]


@pytest.mark.parametrize(
    "text,where",
    [
        ("..\n.x\nG.", "line 2 col 2"),  # unknown character
        ("...\n..\nG..", "line 2 col 3"),  # row too short: first missing column
        ("..G\n....", "line 2 col 4"),  # row too long: first extra column
        ("G#.\n.#.", "line 1 col 3"),  # unreachable start: the first such cell
    ],
)
def test_malformed_maze_errors_name_line_and_column(text, where):
    with pytest.raises(ConfigError) as exc:
        parse_maze(text, source="m.txt")
    assert "m.txt" in str(exc.value) and where in str(exc.value)


def test_malformed_maze_error_kinds():
    with pytest.raises(ConfigError, match="unknown character 'x'"):
        parse_maze("..\n.x\nG.")
    with pytest.raises(ConfigError, match="ragged"):
        parse_maze("...\n..\nG..")
    with pytest.raises(ConfigError, match="unreachable"):
        parse_maze("G#.\n.#.")
    with pytest.raises(ConfigError, match="m.txt: no goal"):  # no cell to point at
        parse_maze("...\n.S.", source="m.txt")
    with pytest.raises(ConfigError, match="S.*unreachable|unreachable"):
        parse_maze("S#G")


def test_wmaze_file_parses_and_every_start_reaches_the_goal():
    m = wmaze()
    d = m.distances()
    assert len(m.goals) == 1
    assert all(d[s] > 0 for s in m.starts)
    assert all(not m.terminal(s) for s in m.starts)


# ---------------------------------------------------------------------------------------
# Cliff edge (section 5.2): s_1..s_h are states 0..h-1; LEFT, STAY, RIGHT = 0, 1, 2
# ---------------------------------------------------------------------------------------
def test_cliff_rules():
    c = Cliff(h=5)
    rng = generator(0, "world")
    assert c.initial(rng) == 0  # starts at s_1
    assert c.n_actions == 3 and c.n_states == 5
    assert [c.transition(2, a, rng) for a in (0, 1, 2)] == [1, 2, 3]
    assert c.transition(0, 0, rng) == 0  # LEFT at s_1 stays
    assert c.transition(4, 2, rng) == 0  # RIGHT at s_h falls back to s_1
    assert c.transition(4, 1, rng) == 4
    assert c.transition(3, None, rng) == 3  # hold
    # +i in s_i (the state after the step)
    assert c.reward(2, 2, 3) == 4.0  # arrive in s_4
    assert c.reward(4, 2, 0) == 1.0  # fell: back in s_1
    assert c.reward(4, 1, 4) == 5.0  # stay in s_5
    assert not any(c.terminal(s) for s in range(5))
    with pytest.raises(ConfigError):
        Cliff(h=1)


# ---------------------------------------------------------------------------------------
# Slip noise
# ---------------------------------------------------------------------------------------
def _frequencies(world, state, action, draws, seed=0):
    rng = generator(seed, "world")
    out = np.array([world.transition(state, action, rng) for _ in range(draws)])
    return {s: float((out == s).mean()) for s in set(out.tolist())}


def test_wmaze_noisy_slips_07_01_01_01():
    w = make_world("wmaze-noisy")
    assert isinstance(w, Slippery) and w.slip == pytest.approx(0.3)
    # the same noise on an open cell where all four moves lead to different cells
    open3 = parse_maze("...\n...\n..G")  # centre = 4; up 1, down 7, right 5, left 3
    noisy = replace(w, base=open3)
    draws = 20000
    for action, target in ((UP, 1), (DOWN, 7), (RIGHT, 5), (LEFT, 3)):
        f = _frequencies(noisy, 4, action, draws, seed=action)
        expect = {s: (0.7 if s == target else 0.1) for s in (1, 7, 5, 3)}
        assert set(f) == set(expect)
        for s, p in expect.items():
            assert abs(f[s] - p) < 5 * np.sqrt(p * (1 - p) / draws)  # 5 sigma


def test_cliff_noisy_slips_09_005_005():
    w = make_world("cliff-noisy")
    assert isinstance(w, Slippery) and w.slip == pytest.approx(0.1)
    draws = 20000
    for action, target in ((0, 4), (1, 5), (2, 6)):  # from s_6 (state 5) of h=10
        f = _frequencies(w, 5, action, draws, seed=10 + action)
        expect = {s: (0.9 if s == target else 0.05) for s in (4, 5, 6)}
        assert set(f) == set(expect)
        for s, p in expect.items():
            assert abs(f[s] - p) < 5 * np.sqrt(p * (1 - p) / draws)


def test_hold_never_slips():
    always = Slippery(Cliff(h=4), 1.0)
    rng = generator(0, "world")
    assert all(always.transition(2, None, rng) == 2 for _ in range(500))
    # and slip = 1 always moves elsewhere than the chosen direction
    assert all(always.transition(2, 1, rng) != 2 for _ in range(500))


def test_noiseless_worlds_are_not_slippery():
    assert not isinstance(make_world("wmaze"), Slippery)
    assert not isinstance(make_world("cliff"), Slippery)
    with pytest.raises(ConfigError):
        make_world("nowhere")


def test_a_maze_file_over_the_size_limit_or_not_a_regular_file_is_refused(tmp_path):
    from dsarsa.envsvc.build import MAX_MAZE_BYTES, load_maze

    big = tmp_path / "big.txt"
    big.write_bytes(b"#" * (MAX_MAZE_BYTES + 1))
    with pytest.raises(ConfigError, match="larger than"):
        load_maze(big)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)  # opening it would block until a writer came
    with pytest.raises(ConfigError, match="not a regular file"):
        load_maze(fifo)
