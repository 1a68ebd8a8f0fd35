"""The composition root: a resolved RunConfig becomes a world, the env core, the learners
and the master; and the results schema. The in-process runner lives here too: it is
Algorithm 2's loop (dsarsa.master.loop) answered with direct calls.

This is the one module that knows every role. Roles and CLI commands import it; the roles
never import each other. It reads maze files, so it is shell, not pure core.
"""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from dsarsa.common.config import (DEFAULT_SLIP, GYM_PREFIX, MODEL_LIMIT, WORLD_NAMES, RunConfig,
                                  parse_prefill)
from dsarsa.common.errors import ConfigError, require
from dsarsa.common.messages import Command, Observation
from dsarsa.common.seeding import generator, run_seed
from dsarsa.common.wire import EpisodeStart
from dsarsa.envsvc.core import EnvCore
from dsarsa.envsvc.delayline import DelaySchedule
from dsarsa.envsvc.gymworld import GymWorld, declared_r_max, make_gym_env
from dsarsa.envsvc.worlds import Cliff, Maze, Slippery, parse_maze
from dsarsa.master.core import MasterCore, RunRecord
from dsarsa.master.loop import Finished, MasterLoop, Observer
from dsarsa.slave.bank import DSarsaBank, LearnerOptions
from dsarsa.slave.mbs import MbsRmax
from dsarsa.slave.policies import Policy
from dsarsa.slave.single import Slave

# -- worlds ---------------------------------------------------------------------------

MAX_MAZE_BYTES = 1 << 20
"""A maze file's size limit: the path may come from a Start message, so /dev/zero or a
FIFO must be refused rather than read."""


def load_maze(path: str | Path) -> Maze:
    p = Path(path)
    try:
        if not stat.S_ISREG(p.stat().st_mode):
            raise ConfigError(f"maze file {path}: not a regular file")
        with p.open("rb") as f:
            data = f.read(MAX_MAZE_BYTES + 1)
        if len(data) > MAX_MAZE_BYTES:
            raise ConfigError(f"maze file {path}: larger than {MAX_MAZE_BYTES} bytes")
        text = data.decode("utf-8")
    except (OSError, ValueError) as exc:        # ValueError: a NUL in the path, or not UTF-8
        raise ConfigError(f"maze file {path!r}: cannot read ({exc.__class__.__name__}: {exc})") from None
    return parse_maze(text, source=str(path), name=f"maze:{path}")


def wmaze() -> Maze:
    """The W-maze: our reconstruction (the paper's Figure 1 cannot be recovered)."""
    text = resources.files("dsarsa.envsvc").joinpath("data/wmaze.txt").read_text(encoding="utf-8")
    return parse_maze(text, source="wmaze.txt", name="wmaze")


def make_world(spec: str, slip: float | None = None, h: int = 10):
    """Build a world from its CLI name: wmaze, wmaze-noisy, cliff, cliff-noisy, maze:PATH
    or gym:ID[:KEY=VALUE,...]."""
    if spec.startswith(GYM_PREFIX):
        base, default_slip = GymWorld(make_gym_env(spec), spec), 0.0
    elif spec.startswith("maze:"):
        base, default_slip = load_maze(spec[len("maze:"):]), 0.0
    elif spec in ("wmaze", "wmaze-noisy"):
        base, default_slip = wmaze(), DEFAULT_SLIP[spec]
    elif spec in ("cliff", "cliff-noisy"):
        base, default_slip = Cliff(h=h), DEFAULT_SLIP[spec]
    else:
        raise ConfigError(f"--world must be one of {', '.join(WORLD_NAMES)}, maze:PATH or gym:ID, "
                          f"got {spec[:80]!r}")
    p = default_slip if slip is None else slip
    return Slippery(base, p, name=spec) if p > 0 else base


def build_world(cfg: RunConfig):
    """The world of a resolved config, after the checks resolve() cannot make alone: the
    world exists (a maze file reads and parses), the prefill is one of its actions, and
    the slaves' count model fits. The CLI and every role given a Start run these."""
    world = make_world(cfg.world, cfg.slip, cfg.h)
    check_learners(cfg, world)
    return world


@dataclass(frozen=True)
class Spaces:
    """What a learner is told of its world: the sizes of its Discrete spaces, R_max."""

    n_states: int
    n_actions: int
    r_max: float | None = None
    obs_start: int = 0
    act_start: int = 0


def world_shape(cfg: RunConfig):
    """What a role that does not step the world needs of it (the slaves, the master): its
    spaces, after build_world's checks. A Gymnasium env is made, read and closed, so that
    only the env service keeps one."""
    world = build_world(cfg)
    gym = world.base if isinstance(world, Slippery) else world
    if not isinstance(gym, GymWorld):
        return world
    gym.close()
    return Spaces(world.n_states, world.n_actions, world.r_max)


def check_learners(cfg: RunConfig, world) -> None:
    """The learners of cfg fit `world` (anything with n_states, n_actions, r_max): the
    prefill is one of its actions, MBS+R-max has an R_max, and the tables fit."""
    parse_prefill(cfg.prefill, world.n_actions)
    if cfg.algo == "mbs-rmax":
        require(rmax_reward(cfg, world) is not None,
                f"--algo mbs-rmax needs R_max, and {cfg.world} declares no reward range: give --rmax-r R")
    S, A = world.n_states, world.n_actions
    # What a learner allocates up front, per slave: Q, the traces and ml, S x A entries of
    # 8 bytes each; MBS+R-max also plans on float S x A x S arrays (about three). The sparse
    # count model grows with the transitions seen, not with S², and is not counted here.
    dense = cfg.algo == "mbs-rmax"
    need = cfg.n_slaves * S * A * 8 * (3 + (3 * S if dense else 0))
    require(need <= MODEL_LIMIT,
            f"model too large: {cfg.n_slaves} slave(s) x {S} states x {A} actions"
            f"{f' x {S} states' if dense else ''} needs {need / 2**20:,.0f} MiB up front, "
            f"limit {MODEL_LIMIT / 2**20:,.0f} MiB (lower --h, --kmax or the maze size)")


def rmax_reward(cfg: RunConfig, world) -> float | None:
    """MBS+R-max's optimistic reward: --rmax-r, else the world's own (None: unknown)."""
    return cfg.rmax_r if cfg.rmax_r is not None else world.r_max


# -- the roles' cores -------------------------------------------------------------------

def build_env(cfg: RunConfig, seed: int, world=None) -> EnvCore:
    world = world or build_world(cfg)
    return EnvCore(world, DelaySchedule.parse(cfg.delay), cfg.prefill,
                   generator(seed, "world"), generator(seed, "delay"),
                   max_steps=cfg.max_steps, budget=cfg.steps)


def apply_request(env: EnvCore, request, command_steps: list, applied_steps: list) -> Observation:
    """One lock-step request to the env: an EpisodeStart resets it (Alg. 2 line 5), a
    Command is applied at the env's current step (line 8), and which command step was
    applied at which step is recorded. The env service applies live requests with it, and
    a replay of the journal the same way."""
    if type(request) is EpisodeStart:
        return env.reset(request.episode)
    command_steps.append(request.step)
    applied_steps.append(env.step_index)
    return env.step(Command(request.episode, env.step_index, request.action))


def learner_options(cfg: RunConfig) -> LearnerOptions:
    schuitema = cfg.algo == "dsarsa"
    return LearnerOptions(
        alpha=cfg.alpha, gamma=cfg.gamma, lam=cfg.lam, policy=Policy.parse(cfg.policy),
        predict=not schuitema, clear_traces=not schuitema,
        confidence_scope=cfg.confidence_scope, confidence_window=cfg.confidence_window,
        early_predict=cfg.early_predict, terminal_update=cfg.terminal_update)


def build_learner(cfg: RunConfig, world, seed: int, ks: Sequence[int] | None = None,
                  options: LearnerOptions | None = None):
    """One learner object for the slaves `ks` (default: all of the run's slaves);
    `options` replaces the ones the config gives (for diagnostics).

    Each slave k draws from generator(seed, 'slave', k) whatever else shares its object,
    so a bank of 16 and 16 banks of one are the same slaves.
    """
    ks = list(cfg.slave_ks if ks is None else ks)
    if cfg.algo == "mbs-rmax":
        (k,) = ks
        return MbsRmax(world.n_states, world.n_actions, k, cfg.gamma, cfg.rmax_t,
                       cfg.rmax_k1, rmax_reward(cfg, world), generator(seed, "slave", k),
                       early_predict=cfg.early_predict, terminal_update=cfg.terminal_update)
    options = options or learner_options(cfg)
    if len(ks) == 1:                       # one slave: the scalar form, bitwise the same
        return Slave(world.n_states, world.n_actions, ks[0], options, generator(seed, "slave", ks[0]))
    return DSarsaBank(world.n_states, world.n_actions, ks, options,
                      [generator(seed, "slave", k) for k in ks])


def build_master(cfg: RunConfig, seed: int) -> MasterCore:
    return MasterCore(seed, generator(seed, "master"))


def build_loop(cfg: RunConfig, master: MasterCore, observers: Sequence[Observer] = ()) -> MasterLoop:
    return MasterLoop(master, cfg.episodes, cfg.steps, observers)


# -- the results schema -----------------------------------------------------------------

@dataclass
class RunOutput:
    record: RunRecord
    lags: list[int]          # the env's measured delay per step (-1: prefill)

    def as_json(self, cfg: RunConfig) -> dict:
        r = self.record
        out = {"seed": r.seed, "episode_returns": r.episode_returns,
               "episode_lengths": r.episode_lengths}
        if cfg.steps is not None:
            out["step_rewards"] = r.step_rewards
        if cfg.algo == "dsarsa-x":
            out["predicted_delay"] = r.predicted_delay
        return out


def results(cfg: RunConfig, outputs: Sequence[RunOutput | None]) -> dict:
    """The results file: the resolved config and every finished run ("incomplete" when
    some of the batch did not finish)."""
    runs = [r.as_json(cfg) for r in outputs if r is not None]
    out = {"config": cfg.to_dict(), "runs": runs}
    if len(runs) < len(outputs):
        out["incomplete"] = True
    return out


def write_json(path: Path, payload: dict) -> None:
    """Write atomically: a reader never sees half a file, a crash never truncates one."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(payload, f, separators=(",", ":"))
        f.write("\n")
    os.replace(tmp, path)


# -- the in-process runner ----------------------------------------------------------------

def run_once(cfg: RunConfig, run: int, progress: Callable[[int], None] | None = None,
             progress_every: int = 2000, observers: Sequence[Observer] = (),
             options: LearnerOptions | None = None) -> RunOutput:
    """Run `run` of a resolved config in this process: Algorithm 2's loop answered by
    direct calls to the env core and the learners (cf. Acme's EnvironmentLoop)."""
    seed = run_seed(cfg.seed, run)
    env = build_env(cfg, seed)
    learner = build_learner(cfg, env.world, seed, options=options)   # every slave of the run
    master = build_master(cfg, seed)
    watch = list(observers)
    if progress is not None:
        def tick(fb, proposals, chosen) -> None:
            if chosen is not None and master.steps % progress_every == 0:
                progress(progress_every)
        watch.append(tick)
    loop = build_loop(cfg, master, watch)
    on_observation, on_proposals, observe, step = (
        loop.on_observation, loop.on_proposals, learner.observe, env.step)   # the hot path
    request = loop.start()
    while type(request) is not Finished:
        obs = env.reset(request.episode) if type(request) is EpisodeStart else step(request)
        request = on_proposals(observe(on_observation(obs)))
    if progress is not None:
        progress(master.steps % progress_every)
    return RunOutput(master.record, env.lags)
