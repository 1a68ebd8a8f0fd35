"""The env role's builder: a resolved RunConfig becomes its world and its env core.

It reads maze files (bounded, regular files only), so it is shell, not pure core. The env
service, `dsarsa run` and the replay of a journal build the env through it, so a world is
made one way wherever it runs.
"""

from __future__ import annotations

from collections.abc import Iterable
from importlib import resources
from pathlib import Path

from dsarsa.common.config import DEFAULT_SLIP, GYM_PREFIX, WORLD_NAMES, RunConfig, parse_delay, parse_prefill
from dsarsa.common.errors import ConfigError
from dsarsa.common.fileio import read_bounded
from dsarsa.common.messages import Command, Observation
from dsarsa.common.protocols import Spaces, World
from dsarsa.common.seeding import generator
from dsarsa.common.wire import EpisodeStart
from dsarsa.envsvc.core import EnvCore
from dsarsa.envsvc.gymworld import GymWorld, make_gym_env
from dsarsa.envsvc.worlds import Cliff, Maze, Slippery, parse_maze

MAX_MAZE_BYTES = 1 << 20
"""A maze file's size limit: the path may come from a Start message, so /dev/zero or a
FIFO must be refused rather than read."""


def load_maze(path: str | Path) -> Maze:
    data = read_bounded(path, MAX_MAZE_BYTES, "maze file")
    try:
        text = data.decode("utf-8")
    except ValueError as exc:
        raise ConfigError(f"maze file {str(path)!r}: cannot read ({exc.__class__.__name__}: {exc})") from None
    return parse_maze(text, source=str(path), name=f"maze:{path}")


def wmaze() -> Maze:
    """The W-maze: our reconstruction (the paper's Figure 1 cannot be recovered)."""
    text = resources.files("dsarsa.envsvc").joinpath("data/wmaze.txt").read_text(encoding="utf-8")
    return parse_maze(text, source="wmaze.txt", name="wmaze")


def make_world(spec: str, slip: float | None = None, h: int = 10) -> World:
    """Build a world from its CLI name: wmaze, wmaze-noisy, cliff, cliff-noisy, maze:PATH
    or gym:ID[:KEY=VALUE,...]."""
    base: Maze | Cliff | GymWorld
    if spec.startswith(GYM_PREFIX):
        base, default_slip = GymWorld(make_gym_env(spec), spec), 0.0
    elif spec.startswith("maze:"):
        base, default_slip = load_maze(spec[len("maze:") :]), 0.0
    elif spec in ("wmaze", "wmaze-noisy"):
        base, default_slip = wmaze(), DEFAULT_SLIP[spec]
    elif spec in ("cliff", "cliff-noisy"):
        base, default_slip = Cliff(h=h), DEFAULT_SLIP[spec]
    else:
        raise ConfigError(f"--world must be one of {', '.join(WORLD_NAMES)}, maze:PATH or gym:ID, got {spec[:80]!r}")
    p = default_slip if slip is None else slip
    return Slippery(base, p, name=spec) if p > 0 else base


def build_world(cfg: RunConfig) -> World:
    """The world of a resolved config, after the checks resolve() cannot make alone: the
    world exists (a maze file reads and parses) and the prefill is one of its actions."""
    world = make_world(cfg.world, cfg.slip, cfg.h)
    assert cfg.prefill is not None, "resolve() sets the prefill"
    parse_prefill(cfg.prefill, world.n_actions)
    return world


def spaces_of(world: World) -> Spaces:
    """What a learner is told of `world`."""
    return Spaces(world.n_states, world.n_actions, world.r_max)


def world_spaces(cfg: RunConfig) -> Spaces:
    """The Spaces of cfg's world, for a role that never steps it (the master, which tells
    the slaves in Start). A Gymnasium env is made, read and closed, so that only the env
    service keeps one."""
    world = build_world(cfg)
    try:
        return spaces_of(world)
    finally:
        gym = world.base if isinstance(world, Slippery) else world
        if isinstance(gym, GymWorld):
            gym.close()


def build_env(cfg: RunConfig, seed: int, world: World | None = None) -> EnvCore:
    """Run `seed`'s env core: the world behind the delay line, with the world's and the
    delay line's Generators."""
    world = world or build_world(cfg)
    assert cfg.prefill is not None, "resolve() sets the prefill"
    return EnvCore(
        world,
        parse_delay(cfg.delay),
        cfg.prefill,
        generator(seed, "world"),
        generator(seed, "delay"),
        max_steps=cfg.max_steps,
        budget=cfg.steps,
        ack=cfg.ack,
    )


def apply_request(
    env: EnvCore, request: EpisodeStart | Command, command_steps: list[int], applied_steps: list[int]
) -> Observation:
    """One lock-step request to the env: an EpisodeStart resets it (Alg. 2 line 5), a
    Command is applied at the env's current step (line 8), and which command step was
    applied at which step is recorded. The env service applies live requests with it, and
    a replay of the journal the same way. With acks on, an observation's ack is the request
    step of the command applied, which in real time (--tick-ms) is older than the env's
    step."""
    if type(request) is EpisodeStart:
        return env.reset(request.episode)
    assert isinstance(request, Command)
    command_steps.append(request.step)
    applied_steps.append(env.step_index)
    return env.step(Command(request.episode, env.step_index, request.action), request.step)


def replay_env(
    cfg: RunConfig, seed: int, requests: Iterable[EpisodeStart | Command], world: World | None = None
) -> tuple[list[int], list[int], list[int]]:
    """A finished run's env measurements, re-derived from its requests in order: (the
    measured lag of every step, the command step and the applied step of every command)."""
    env = build_env(cfg, seed, world)
    command_steps: list[int] = []
    applied_steps: list[int] = []
    for request in requests:
        apply_request(env, request, command_steps, applied_steps)
    return env.lags, command_steps, applied_steps
