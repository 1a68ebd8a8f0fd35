"""The run flags shared by `dsarsa run` and `dsarsa up`, and their mapping to RunConfig."""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from dsarsa.common.config import ALGOS, RunConfig
from dsarsa.common.errors import ConfigError
from dsarsa.common.link import Latency
from dsarsa.deploy.argparser import ArgumentParser as ArgumentParser  # the commands' parser
from dsarsa.master.options import MasterOptions


def add_run_arguments(p: argparse.ArgumentParser, out_required: bool = True) -> None:
    d = RunConfig()
    g = p.add_argument_group("world")
    g.add_argument(
        "--world",
        default=d.world,
        help="wmaze, wmaze-noisy, cliff, cliff-noisy, maze:PATH or gym:ID[:KEY=VALUE,...] "
        "(a registered Gymnasium env with Discrete spaces; needs the [gym] extra)",
    )
    g.add_argument("--slip", type=float, help="action noise: P(replaced by a random other action)")
    g.add_argument("--h", type=int, default=d.h, help="cliff states s_1..s_h (default %(default)s)")
    g.add_argument(
        "--delay",
        default=d.delay,
        help="true control delay K, or K@STEP,K@STEP,...; or random for each command: LO-HI "
        "(uniform) or K:P,K:P,... (delay K with probability P). A random delay's link is "
        "ordered: command n arrives at step max(n + d_n, the arrival of command n-1); each "
        "step applies the newest arrived command and holds it while nothing newer comes; a "
        "command overtaken on arrival is never applied; before the first arrival, the "
        "prefill (default %(default)s)",
    )
    g.add_argument(
        "--prefill", default=d.prefill, help="hold, random or an action index (default hold; random on gym:ID worlds)"
    )
    g.add_argument(
        "--ack",
        action="store_true",
        help="each observation carries the step of the command applied to produce it (none for the "
        "prefill), as a plant echoes a sequence number; without it nothing about the delay crosses the link",
    )
    g = p.add_argument_group("learner")
    g.add_argument("--algo", default=d.algo, help=f"{', '.join(ALGOS)} (default %(default)s)")
    g.add_argument("--k", type=int, help="delay a known-delay learner assumes (default: the true initial delay)")
    g.add_argument("--kmax", type=int, help="dsarsa-x: slaves k = 0..kmax (paper: 15; 5 on wmaze-noisy)")
    g.add_argument("--alpha", type=float, help="learning rate (default: the paper's for the world)")
    g.add_argument("--gamma", type=float, help="discount factor (default: the paper's)")
    g.add_argument("--lam", type=float, help="trace decay λ (default: the paper's)")
    g.add_argument("--policy", help="greedy, softmax:BETA or egreedy:EPS (default: the paper's)")
    g.add_argument("--confidence-scope", default=d.confidence_scope, help="episode (paper) or run")
    g.add_argument(
        "--confidence-window",
        type=int,
        default=d.confidence_window,
        help="confidence over the last W predictions (0: all, the paper)",
    )
    g.add_argument("--early-predict", action="store_true", help="predict from step 0 (hold prefill)")
    g.add_argument(
        "--no-terminal-update",
        dest="terminal_update",
        action="store_false",
        help="do not learn an episode's last transitions (Algorithm 1 as written)",
    )
    g.add_argument("--rmax-t", type=int, default=d.rmax_t, help="MBS+R-max planning horizon T")
    g.add_argument("--rmax-k1", type=int, help="MBS+R-max visits to know a pair (paper: 1, noisy 10)")
    g.add_argument(
        "--rmax-r",
        type=float,
        help="MBS+R-max optimistic reward R_max (default: the world's; on gym:ID the env's reward_range)",
    )
    g = p.add_argument_group("budget")
    g.add_argument("--episodes", type=int, help="episodes per run (maze default 100)")
    g.add_argument("--max-steps", type=int, help="truncate an episode after M steps (default 10000)")
    g.add_argument("--steps", type=int, help="steps per run in all (cliff default 3000)")
    g.add_argument("--runs", type=int, default=d.runs, help="independent runs (default %(default)s)")
    g.add_argument("--seed", type=int, default=d.seed, help="root seed; run r uses seed+r")
    g.add_argument("--out", required=out_required, help="results file, FILE.json")


def defaulted(args: argparse.Namespace) -> list[str]:
    """The meta-parameters the flags leave to the defaults."""
    names = RunConfig.__dataclass_fields__
    return RunConfig(**{k: v for k, v in vars(args).items() if k in names}).defaulted()


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The resolved RunConfig; ConfigError names the first broken rule. What needs the
    world (a maze file, the prefill, the model size) each command checks with its role's
    builder (deploy.compose.check_config for run and up)."""
    names = RunConfig.__dataclass_fields__
    return RunConfig(**{k: v for k, v in vars(args).items() if k in names}).resolve()


def check_out_path(path: str, suffix: str = ".json") -> Path:
    """Refuse an output path that cannot be written before any work is done."""
    p = Path(path)
    if p.suffix != suffix:
        raise ConfigError(f"--out must end in {suffix}, got {path!r}")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"--out folder {str(parent)!r} does not exist")
    if p.is_dir():
        raise ConfigError(f"--out {path!r} is a folder")
    try:  # a temporary file as the atomic write makes one (common.fileio), made and removed now
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{p.name}.", suffix=".tmp")
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise ConfigError(f"--out {path!r} cannot be written ({exc.strerror or exc})") from None
    return p


def add_master_arguments(p: argparse.ArgumentParser) -> None:
    """The master's own flags, shared by `dsarsa master` and `dsarsa up`."""
    d = MasterOptions(out=Path("unused.json"))
    g = p.add_argument_group("faults and link")
    g.add_argument(
        "--step-timeout",
        type=float,
        default=d.step_timeout,
        help="seconds to wait for the slaves' proposals of a step (default %(default)s)",
    )
    g.add_argument(
        "--demote-after",
        type=int,
        default=d.demote_after,
        help="missed deadlines in a row after which a slave is not waited for "
        "until it answers in time again (default %(default)s)",
    )
    g.add_argument(
        "--on-slave-loss",
        choices=("wait", "skip"),
        default=None,
        help="wait: a slave that is present is waited for however late, so lock-step "
        "results equal dsarsa run's; skip: after --step-timeout it is left out of "
        "the step (default: wait, but skip under dsarsa up --tick-ms)",
    )
    g.add_argument(
        "--slave-timeout",
        type=float,
        default=d.slave_timeout,
        help="under wait: seconds a present slave may be silent on one step before it "
        "is taken out as lost; dsarsa up then kills and restarts it, and it "
        "rejoins from the journal (default %(default)s)",
    )
    g.add_argument(
        "--rejoin-timeout",
        type=float,
        default=d.rejoin_timeout,
        help="seconds a lost slave is waited for to rejoin from the journal, under "
        "--on-slave-loss wait, before the run goes on without it (default %(default)s)",
    )
    g.add_argument(
        "--resend-ms",
        type=float,
        default=d.resend_ms,
        help="send a step message again when its answers have not all come within "
        "this many ms; the env and slaves answer a resend from their cache "
        "(default %(default)s)",
    )
    g.add_argument(
        "--env-timeout",
        type=float,
        default=d.env_timeout,
        help="seconds with no awaited answer, every role present, after which the run stops; under "
        "wait with a journal it waits on and asks for a router restart, until --rejoin-timeout (default %(default)s)",
    )
    g.add_argument(
        "--ready-timeout",
        type=float,
        default=d.ready_timeout,
        help="seconds to wait for env and slaves to be present (default %(default)s)",
    )
    g.add_argument(
        "--link-latency-ms",
        default=None,
        metavar="D[:J]",
        help="hold each message on the master<->env link D ms (± J, seeded)",
    )
    g.add_argument(
        "--progress-every",
        type=int,
        default=d.progress_every,
        help="print progress every N steps (default %(default)s)",
    )
    g.add_argument(
        "--journal",
        metavar="PATH",
        help="append every step to this run journal, for `dsarsa replay` (dsarsa up: "
        "RUN_DIR/journal.dsj unless --no-journal; a bare master: none)",
    )


def on_slave_loss(args: argparse.Namespace) -> str:
    """--on-slave-loss, or its default: skip under --tick-ms (time does not stop), else wait."""
    return args.on_slave_loss or ("skip" if getattr(args, "tick_ms", 0) else "wait")


def master_options(args: argparse.Namespace, out: Path, resume: bool = False) -> MasterOptions:
    """The master's options from its flags; ConfigError names the first broken rule."""
    journal = Path(args.journal) if args.journal else None
    if journal is not None:
        parent = journal.parent if str(journal.parent) else Path(".")
        if not parent.is_dir():
            raise ConfigError(f"--journal folder {str(parent)!r} does not exist")
        if journal.is_dir():
            raise ConfigError(f"--journal {args.journal!r} is a folder")
    return MasterOptions(
        out=out,
        step_timeout=args.step_timeout,
        env_timeout=args.env_timeout,
        ready_timeout=args.ready_timeout,
        link_latency=Latency.parse(args.link_latency_ms),
        progress_every=args.progress_every,
        demote_after=args.demote_after,
        resend_ms=args.resend_ms,
        journal=journal,
        rejoin_timeout=args.rejoin_timeout,
        slave_timeout=args.slave_timeout,
        on_slave_loss=on_slave_loss(args),
        resume=resume,
    )


def master_flags(args: argparse.Namespace) -> list[str]:
    """The master's flags of args, to pass on to a `dsarsa master` process."""
    out = [
        "--step-timeout",
        repr(args.step_timeout),
        "--demote-after",
        str(args.demote_after),
        "--env-timeout",
        repr(args.env_timeout),
        "--ready-timeout",
        repr(args.ready_timeout),
        "--progress-every",
        str(args.progress_every),
        "--resend-ms",
        repr(args.resend_ms),
        "--rejoin-timeout",
        repr(args.rejoin_timeout),
        "--slave-timeout",
        repr(args.slave_timeout),
        "--on-slave-loss",
        on_slave_loss(args),
    ]
    out += ["--journal", args.journal] if args.journal else []
    return out + (["--link-latency-ms", args.link_latency_ms] if args.link_latency_ms else [])
