"""The slave role's builder: a resolved RunConfig and the Spaces of its world become the
learner of one slave, or one object for many (a bank), with each slave's own Generator.

A slave is told its world's Spaces (in the master's Start); it never builds a world.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from dsarsa.common.config import MODEL_LIMIT, RunConfig
from dsarsa.common.errors import ConfigError, require
from dsarsa.common.protocols import Learner, Spaces
from dsarsa.common.seeding import generator
from dsarsa.slave.bank import DSarsaBank, LearnerOptions
from dsarsa.slave.jitter import DSarsaR
from dsarsa.slave.mbs import MbsRmax
from dsarsa.slave.policies import Policy


def rmax_reward(cfg: RunConfig, spaces: Spaces) -> float | None:
    """MBS+R-max's optimistic reward: --rmax-r, else the world's own (None: unknown)."""
    return cfg.rmax_r if cfg.rmax_r is not None else spaces.r_max


def check_learners(cfg: RunConfig, spaces: Spaces) -> None:
    """The learners of cfg fit a world of `spaces`: MBS+R-max has an R_max, and the tables
    fit in memory."""
    if cfg.algo == "mbs-rmax":
        require(
            rmax_reward(cfg, spaces) is not None,
            f"--algo mbs-rmax needs R_max, and {cfg.world} declares no reward range: give --rmax-r R",
        )
    S, A = spaces.n_states, spaces.n_actions
    # What a learner allocates up front, per slave: Q, the traces and ml, S x A entries of
    # 8 bytes each; MBS+R-max also plans on float S x A x S arrays (about three). The sparse
    # count model grows with the transitions seen, not with S², and is not counted here.
    dense = cfg.algo == "mbs-rmax"
    need = cfg.n_slaves * S * A * 8 * (3 + (3 * S if dense else 0))
    require(
        need <= MODEL_LIMIT,
        f"model too large: {cfg.n_slaves} slave(s) x {S} states x {A} actions"
        f"{f' x {S} states' if dense else ''} needs {need / 2**20:,.0f} MiB up front, "
        f"limit {MODEL_LIMIT / 2**20:,.0f} MiB (lower --h, --kmax or the maze size)",
    )


def learner_options(cfg: RunConfig) -> LearnerOptions:
    """Algorithm 1's settings for cfg; Schuitema's dSARSA(λ) is the same slave with no
    prediction and its traces not cleared."""
    schuitema = cfg.algo == "dsarsa"
    assert cfg.alpha is not None and cfg.gamma is not None and cfg.lam is not None and cfg.policy is not None, (
        "resolve() sets alpha, gamma, lam and the policy of every learner but MBS+R-max"
    )
    return LearnerOptions(
        alpha=cfg.alpha,
        gamma=cfg.gamma,
        lam=cfg.lam,
        policy=Policy.parse(cfg.policy),
        predict=not schuitema,
        clear_traces=not schuitema,
        confidence_scope=cfg.confidence_scope,
        confidence_window=cfg.confidence_window,
        early_predict=cfg.early_predict,
        terminal_update=cfg.terminal_update,
    )


def build_learner(
    cfg: RunConfig,
    spaces: Spaces,
    seed: int,
    ks: Sequence[int] | None = None,
    options: LearnerOptions | None = None,
    compiled: bool = True,
    told: Callable[[int], dict[int, int]] | None = None,
) -> Learner:
    """One learner object for the slaves `ks` (default: all of the run's slaves);
    `options` replaces the ones the config gives (for diagnostics); `compiled` runs
    Algorithm 1's kernel compiled rather than interpreted (the same bits); `told` is
    dsarsa-r's diagnostic (slave/jitter.py), the delay line's arrivals_ahead.

    Each slave k draws from generator(seed, 'slave', k) whatever else shares its object,
    so a bank of 16 and 16 banks of one are the same slaves.
    """
    ks = list(cfg.slave_ks if ks is None else ks)
    if cfg.algo == "mbs-rmax":
        (k,) = ks
        r_max = rmax_reward(cfg, spaces)
        if r_max is None:
            raise ConfigError("--algo mbs-rmax needs R_max: give --rmax-r R")
        assert cfg.gamma is not None and cfg.rmax_k1 is not None, "resolve() sets gamma and rmax_k1"
        return MbsRmax(
            spaces.n_states,
            spaces.n_actions,
            k,
            cfg.gamma,
            cfg.rmax_t,
            cfg.rmax_k1,
            r_max,
            generator(seed, "slave", k),
            early_predict=cfg.early_predict,
            terminal_update=cfg.terminal_update,
        )
    options = options or learner_options(cfg)
    if cfg.algo == "dsarsa-r":
        (k,) = ks
        return DSarsaR(spaces.n_states, spaces.n_actions, k, options, generator(seed, "slave", k), cfg.ack, told)
    require(told is None, f"only --algo dsarsa-r can be told the arrivals, not {cfg.algo}")
    rngs = [generator(seed, "slave", k) for k in ks]
    return DSarsaBank(spaces.n_states, spaces.n_actions, ks, options, rngs, compiled=compiled)
