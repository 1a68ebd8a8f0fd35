"""The in-process engine: world, delay line, master and slaves in one loop (cf. Acme's
EnvironmentLoop). It passes exactly the messages the distributed service carries, so the
service only moves these objects into processes."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from dsarsa.common.config import RunConfig
from dsarsa.common.seeding import generator, run_seed
from dsarsa.envsvc.core import EnvCore
from dsarsa.envsvc.delayline import DelaySchedule
from dsarsa.envsvc.worlds import make_world
from dsarsa.master.core import MasterCore, RunRecord
from dsarsa.slave.factory import make_learner


def make_env(cfg: RunConfig, seed: int, world=None) -> EnvCore:
    world = world or make_world(cfg.world, cfg.slip, cfg.h)
    return EnvCore(world, DelaySchedule.parse(cfg.delay), cfg.prefill,
                   generator(seed, "world"), generator(seed, "delay"),
                   max_steps=cfg.max_steps, budget=cfg.steps)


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


def run_episodes(env: EnvCore, learners: list, master: MasterCore, episodes: int | None,
                 progress: Callable[[int], None] | None = None,
                 progress_every: int = 2000) -> None:
    """Drive whole episodes until `episodes` are done or the env's step budget is spent."""
    episode = 0
    while (episodes is None or episode < episodes) and not env.exhausted:
        obs = env.reset(episode)
        while True:
            fb = master.feedback(obs)                                      # Alg. 2 line 9
            proposals = [p for learner in learners for p in learner.observe(fb)]  # line 7
            if fb.last:
                break
            command = master.decide(fb.episode, fb.step, proposals)      # line 8
            obs = env.step(command)
            if progress is not None and master.steps % progress_every == 0:
                progress(progress_every)
        episode += 1
    if progress is not None:
        progress(master.steps % progress_every)


def run_once(cfg: RunConfig, run: int, progress: Callable[[int], None] | None = None) -> RunOutput:
    """Run `run` of a resolved configuration, in this process."""
    seed = run_seed(cfg.seed, run)
    env = make_env(cfg, seed)
    learners = [make_learner(cfg, env.world, seed)]
    master = MasterCore(seed, generator(seed, "master"))
    run_episodes(env, learners, master, cfg.episodes, progress)
    return RunOutput(master.record, env.lags)


