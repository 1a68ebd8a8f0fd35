"""The run flags shared by `dsarsa run` and `dsarsa up`, and their mapping to RunConfig."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from dsarsa.common.config import ALGOS, RunConfig, checked_world
from dsarsa.common.errors import ConfigError


class ArgumentParser(argparse.ArgumentParser):
    """argparse, but every error is one line naming the value, with exit status 2."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        raise ConfigError(message)


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    d = RunConfig()
    g = p.add_argument_group("world")
    g.add_argument("--world", default=d.world, help="wmaze, wmaze-noisy, cliff, cliff-noisy or maze:PATH")
    g.add_argument("--slip", type=float, help="action noise: P(replaced by a random other action)")
    g.add_argument("--h", type=int, default=d.h, help="cliff states s_1..s_h (default %(default)s)")
    g.add_argument("--delay", default=d.delay, help="true control delay K, or K@STEP,K@STEP,... (default %(default)s)")
    g.add_argument("--prefill", default=d.prefill, help="hold, random or an action index (default %(default)s)")
    g = p.add_argument_group("learner")
    g.add_argument("--algo", default=d.algo, help=f"{', '.join(ALGOS)} (default %(default)s)")
    g.add_argument("--k", type=int, help="delay a known-delay learner assumes (default: the true initial delay)")
    g.add_argument("--kmax", type=int, help="dsarsa-x: slaves k = 0..kmax (paper: 15; 5 on wmaze-noisy)")
    g.add_argument("--alpha", type=float, help="learning rate (default: the paper's for the world)")
    g.add_argument("--gamma", type=float, help="discount factor (default: the paper's)")
    g.add_argument("--lam", type=float, help="trace decay λ (default: the paper's)")
    g.add_argument("--policy", help="greedy, softmax:BETA or egreedy:EPS (default: the paper's)")
    g.add_argument("--confidence-scope", default=d.confidence_scope, help="episode (paper) or run")
    g.add_argument("--confidence-window", type=int, default=d.confidence_window,
                   help="confidence over the last W predictions (0: all, the paper)")
    g.add_argument("--early-predict", action="store_true", help="predict from step 0 (hold prefill)")
    g.add_argument("--no-terminal-update", dest="terminal_update", action="store_false",
                   help="do not learn an episode's last transitions (Algorithm 1 as written)")
    g.add_argument("--rmax-t", type=int, default=d.rmax_t, help="MBS+R-max planning horizon T")
    g.add_argument("--rmax-k1", type=int, help="MBS+R-max visits to know a pair (paper: 1, noisy 10)")
    g = p.add_argument_group("budget")
    g.add_argument("--episodes", type=int, help="episodes per run (maze default 100)")
    g.add_argument("--max-steps", type=int, help="truncate an episode after M steps (default 10000)")
    g.add_argument("--steps", type=int, help="steps per run in all (cliff default 3000)")
    g.add_argument("--runs", type=int, default=d.runs, help="independent runs (default %(default)s)")
    g.add_argument("--seed", type=int, default=d.seed, help="root seed; run r uses seed+r")
    g.add_argument("--out", required=True, help="results file, FILE.json")


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The resolved RunConfig; ConfigError names the first broken rule."""
    names = RunConfig.__dataclass_fields__
    cfg = RunConfig(**{k: v for k, v in vars(args).items() if k in names}).resolve()
    checked_world(cfg)                                   # a bad maze file fails here, once
    return cfg


def check_out_path(path: str, suffix: str = ".json") -> Path:
    """Refuse an output path that cannot be written before any work is done."""
    p = Path(path)
    if p.suffix != suffix:
        raise ConfigError(f"--out must end in {suffix}, got {path!r}")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"--out folder {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"--out folder {str(parent)!r} is not writable")
    return p
