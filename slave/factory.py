"""Build the learners a run needs from its resolved configuration."""

from __future__ import annotations

from dsarsa.common.config import RunConfig
from dsarsa.common.seeding import generator
from dsarsa.slave.bank import DSarsaBank, LearnerOptions
from dsarsa.slave.mbs import MbsRmax
from dsarsa.slave.policies import Policy
from dsarsa.slave.single import Slave


def learner_options(cfg: RunConfig) -> LearnerOptions:
    schuitema = cfg.algo == "dsarsa"
    return LearnerOptions(
        alpha=cfg.alpha, gamma=cfg.gamma, lam=cfg.lam, policy=Policy.parse(cfg.policy),
        predict=not schuitema, clear_traces=not schuitema,
        confidence_scope=cfg.confidence_scope, confidence_window=cfg.confidence_window,
        early_predict=cfg.early_predict, terminal_update=cfg.terminal_update)


def make_learner(cfg: RunConfig, world, seed: int, ks: list[int] | None = None):
    """One learner object for the slaves `ks` (default: all of the run's slaves).

    Each slave k draws from generator(seed, 'slave', k) whatever else shares its object,
    so a bank of 16 and 16 banks of one are the same slaves.
    """
    ks = cfg.slave_ks if ks is None else ks
    if cfg.algo == "mbs-rmax":
        (k,) = ks
        return MbsRmax(world.n_states, world.n_actions, k, cfg.gamma, cfg.rmax_t,
                       cfg.rmax_k1, world.r_max, generator(seed, "slave", k))
    if len(ks) == 1:                       # one slave: the scalar form, bitwise the same
        return Slave(world.n_states, world.n_actions, ks[0], learner_options(cfg),
                     generator(seed, "slave", ks[0]))
    return DSarsaBank(world.n_states, world.n_actions, ks, learner_options(cfg),
                      [generator(seed, "slave", k) for k in ks])
