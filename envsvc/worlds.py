"""The paper's worlds as small pure objects: state is an int, randomness is passed in.

A world has `initial(rng)`, `transition(state, action, rng)`, `reward(state, action,
next_state)` and `terminal(state)`, in the manner of Gymnasium's FuncEnv, and `step(state,
action, rng)` -> (next state, reward, terminated, truncated), which is what the env core
calls (a Gymnasium env, envsvc/gymworld.py, has only that). `action` is an
index, or None for "no command has arrived yet" (the delay line's `hold` prefill): the
world stays put, and time and reward still run.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dsarsa.common.errors import ConfigError, require
from dsarsa.common.protocols import World

HOLD = None

_MOVES = {"UP": (-1, 0), "DOWN": (1, 0), "RIGHT": (0, 1), "LEFT": (0, -1)}
MAZE_ACTIONS = ("UP", "DOWN", "RIGHT", "LEFT")
CLIFF_ACTIONS = ("LEFT", "STAY", "RIGHT")


class FuncWorld:
    """`step` from the four functions; a paper world never truncates by itself."""

    def transition(self, state: int, action: int | None, rng: np.random.Generator) -> int:
        raise NotImplementedError

    def reward(self, state: int, action: int | None, next_state: int) -> float:
        raise NotImplementedError

    def terminal(self, state: int) -> bool:
        raise NotImplementedError

    def step(self, state: int, action: int | None, rng: np.random.Generator) -> tuple[int, float, bool, bool]:
        after = self.transition(state, action, rng)
        return after, self.reward(state, action, after), self.terminal(after), False


@dataclass(frozen=True)
class Maze(FuncWorld):
    """A grid maze: `#` wall, `.` free, `G` goal, `S` start. Reward -1 a step; ends on G.

    With no `S` cell the start is uniform over free non-goal cells. A move into a wall
    (or off the grid) stays put. States are the non-wall cells in row-major order.
    """

    name: str
    rows: tuple[str, ...]
    cells: tuple[tuple[int, int], ...]
    goals: frozenset[int]
    starts: tuple[int, ...]
    table: tuple[tuple[int, ...], ...]
    action_names: tuple[str, ...] = MAZE_ACTIONS
    episodic: bool = True
    #: R-max's optimistic reward for an unknown pair: 0, the value of being at the goal
    #: (every real step costs -1). The paper does not say; this is our choice.
    r_max: float = 0.0
    step_reward: float = -1.0

    @property
    def n_states(self) -> int:
        return len(self.cells)

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    def initial(self, rng: np.random.Generator) -> int:
        return self.starts[int(rng.integers(len(self.starts)))]

    def transition(self, state: int, action: int | None, rng: np.random.Generator) -> int:
        return state if action is None else self.table[state][action]

    def reward(self, state: int, action: int | None, next_state: int) -> float:
        return self.step_reward

    def terminal(self, state: int) -> bool:
        return state in self.goals

    def step(self, state: int, action: int | None, rng: np.random.Generator) -> tuple[int, float, bool, bool]:
        """FuncWorld.step with its three calls inlined (the per-step path)."""
        after = state if action is None else self.table[state][action]
        return after, self.step_reward, after in self.goals, False

    def distances(self) -> np.ndarray:
        """Shortest number of moves from each state to the nearest goal (BFS)."""
        before: list[list[int]] = [[] for _ in range(self.n_states)]  # s -> states one move before
        for p, row in enumerate(self.table):
            for s in set(row):
                before[s].append(p)
        dist = np.full(self.n_states, -1, dtype=np.int64)
        queue = deque(self.goals)
        for g in self.goals:
            dist[g] = 0
        while queue:  # O(S * A), not O(S^2)
            s = queue.popleft()
            for p in before[s]:
                if dist[p] < 0:
                    dist[p] = dist[s] + 1
                    queue.append(p)
        return dist


def parse_maze(text: str, source: str = "<string>", name: str = "maze") -> Maze:
    """Parse a maze; a malformed one is refused with the line and column of the fault."""
    lines = [ln.rstrip("\r") for ln in text.split("\n")]
    while lines and not lines[-1].strip():
        lines.pop()
    require(bool(lines), f"maze file {source}: empty")
    width = len(lines[0])
    cells: list[tuple[int, int]] = []
    index: dict[tuple[int, int], int] = {}
    goals: list[int] = []
    starts: list[int] = []
    for r, line in enumerate(lines):
        if len(line) != width:
            raise ConfigError(
                f"maze file {source} line {r + 1} col {min(len(line), width) + 1}: "
                f"ragged row, length {len(line)} but line 1 has {width}"
            )
        for c, ch in enumerate(line):
            if ch not in "#.GS":
                raise ConfigError(
                    f"maze file {source} line {r + 1} col {c + 1}: unknown character {ch!r} (allowed: # . G S)"
                )
            if ch == "#":
                continue
            index[(r, c)] = len(cells)
            cells.append((r, c))
            if ch == "G":
                goals.append(index[(r, c)])
            elif ch == "S":
                starts.append(index[(r, c)])
    require(bool(goals), f"maze file {source}: no goal cell 'G'")
    if not starts:
        starts = [i for i in range(len(cells)) if i not in goals]
    require(bool(starts), f"maze file {source}: no free cell to start from")
    table = []
    for r, c in cells:
        row = []
        for a in MAZE_ACTIONS:
            dr, dc = _MOVES[a]
            row.append(index.get((r + dr, c + dc), index[(r, c)]))
        table.append(tuple(row))
    maze = Maze(
        name=name,
        rows=tuple(lines),
        cells=tuple(cells),
        goals=frozenset(goals),
        starts=tuple(starts),
        table=tuple(table),
    )
    dist = maze.distances()
    for s in starts:
        if dist[s] < 0:
            r, c = cells[s]
            raise ConfigError(f"maze file {source} line {r + 1} col {c + 1}: goal unreachable from this start cell")
    return maze


@dataclass(frozen=True)
class Cliff(FuncWorld):
    """The cliff edge: states s_1..s_h, actions LEFT, STAY, RIGHT, start s_1.

    Reward is +i on arriving in (or holding at) s_i: the paper says "a reward of +i when
    agent is in state s_i"; we read it as the state after the step. RIGHT at s_h returns
    to s_1. LEFT at s_1 stays. One endless episode (the run's step budget truncates it).
    """

    h: int = 10
    name: str = "cliff"
    action_names: tuple[str, ...] = CLIFF_ACTIONS
    episodic: bool = False

    def __post_init__(self) -> None:
        require(self.h >= 2, f"--h must be >= 2, got {self.h}")

    @property
    def n_states(self) -> int:
        return self.h

    @property
    def n_actions(self) -> int:
        return 3

    @property
    def r_max(self) -> float:
        return float(self.h)

    def initial(self, rng: np.random.Generator) -> int:
        return 0

    def transition(self, state: int, action: int | None, rng: np.random.Generator) -> int:
        if action is None or action == 1:
            return state
        if action == 0:
            return max(state - 1, 0)
        return 0 if state == self.h - 1 else state + 1

    def reward(self, state: int, action: int | None, next_state: int) -> float:
        return float(next_state + 1)

    def terminal(self, state: int) -> bool:
        return False


class NamedWorld(World, Protocol):
    """A world that also names its actions and says whether it is episodic (every world
    here: Slippery passes both on from its base)."""

    @property
    def action_names(self) -> tuple[str, ...]: ...
    @property
    def episodic(self) -> bool: ...


@dataclass(frozen=True)
class Slippery:
    """Noise: with probability `slip` the chosen action is replaced by a uniformly random
    *other* action. A hold (no command yet) never slips. Any world can be its base."""

    base: NamedWorld
    slip: float
    name: str = field(default="")

    def __post_init__(self) -> None:
        require(0.0 <= self.slip <= 1.0, f"--slip must be in [0, 1], got {self.slip}")

    @property
    def n_states(self) -> int:
        return self.base.n_states

    @property
    def n_actions(self) -> int:
        return self.base.n_actions

    @property
    def action_names(self) -> tuple[str, ...]:
        return self.base.action_names

    @property
    def episodic(self) -> bool:
        return self.base.episodic

    @property
    def r_max(self) -> float | None:
        return self.base.r_max

    def initial(self, rng: np.random.Generator) -> int:
        return self.base.initial(rng)

    def _slip(self, action: int | None, rng: np.random.Generator) -> int | None:
        if action is not None and self.slip > 0.0 and rng.random() < self.slip:
            other = int(rng.integers(self.base.n_actions - 1))
            action = other if other < action else other + 1
        return action

    def transition(self, state: int, action: int | None, rng: np.random.Generator) -> int:
        assert isinstance(self.base, FuncWorld), "transition and reward are a paper world's"
        return self.base.transition(state, self._slip(action, rng), rng)

    def step(self, state: int, action: int | None, rng: np.random.Generator) -> tuple[int, float, bool, bool]:
        return self.base.step(state, self._slip(action, rng), rng)

    def reward(self, state: int, action: int | None, next_state: int) -> float:
        assert isinstance(self.base, FuncWorld), "transition and reward are a paper world's"
        return self.base.reward(state, action, next_state)

    def terminal(self, state: int) -> bool:
        return self.base.terminal(state)
