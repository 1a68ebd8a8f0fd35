"""The composition root: each role's builder (envsvc.build, slave.build, master.build)
joined into one process, and the checks the CLI makes before anything starts.

`run_once` is the in-process driver of Algorithm 2's loop (dsarsa.master.loop): the loop's
requests are answered with direct calls to the env core and the learners, in the manner
of Acme's EnvironmentLoop. The master service answers the same loop with messages.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from dsarsa.common.config import RunConfig
from dsarsa.common.messages import Command
from dsarsa.common.protocols import Learner, Spaces
from dsarsa.common.seeding import run_seed
from dsarsa.common.wire import EpisodeStart
from dsarsa.envsvc.build import build_env, spaces_of, world_spaces
from dsarsa.master.build import build_loop, build_master
from dsarsa.master.loop import Finished, Observer
from dsarsa.master.results import RunOutput
from dsarsa.slave.bank import LearnerOptions
from dsarsa.slave.build import build_learner, check_learners


def check_config(cfg: RunConfig) -> Spaces:
    """The checks a resolved config cannot make alone, made once before any work: the world
    exists (a maze file reads and parses), the prefill is one of its actions, and the
    learners fit it (R_max for MBS+R-max, the model-size rule). Returns its Spaces."""
    spaces = world_spaces(cfg)
    check_learners(cfg, spaces)
    return spaces


def replay_learner(cfg: RunConfig, seed: int) -> Learner:
    """Every slave of run `seed` in one learner, for master.replay's proposal check."""
    return build_learner(cfg, world_spaces(cfg), seed)


def run_once(
    cfg: RunConfig,
    run: int,
    progress: Callable[[int], None] | None = None,
    progress_every: int = 2000,
    observers: Sequence[Observer] = (),
    options: LearnerOptions | None = None,
    told: bool = False,
) -> RunOutput:
    """Run `run` of a resolved config in this process: Algorithm 2's loop answered by
    direct calls to the env core and the learners; `options` replaces the learners'
    settings, and `told` tells dsarsa-r each command's arrival in advance (diagnostics)."""
    seed = run_seed(cfg.seed, run)
    env = build_env(cfg, seed)
    learner = build_learner(  # every slave of the run
        cfg, spaces_of(env.world), seed, options=options, told=env.line.arrivals_ahead if told else None
    )
    master = build_master(cfg, seed)
    loop = build_loop(cfg, master, observers)
    on_observation, on_proposals, observe, step = (
        loop.on_observation,
        loop.on_proposals,
        learner.observe,
        env.step,
    )  # the hot path
    tick = progress_every if progress is not None else math.inf  # the next progress report, in steps decided
    request: Command | EpisodeStart | Finished = loop.start()
    while type(request) is not Finished:
        obs = env.reset(request.episode) if type(request) is EpisodeStart else step(request)
        request = on_proposals(observe(on_observation(obs)))
        if master.steps >= tick:
            progress(progress_every)  # type: ignore[misc]  # tick is finite only with progress
            tick += progress_every
    if progress is not None:
        progress(master.steps % progress_every)
    return RunOutput(master.record, env.lags)
