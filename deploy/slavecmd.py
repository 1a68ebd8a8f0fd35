"""`dsarsa slave --k K`: a slave role's command line. It turns the flags into the slave
service's settings (its k and link) and hands them to dsarsa.slave.service; the learner
itself is built from the master's Start."""

from __future__ import annotations

import argparse

from dsarsa.common.errors import require
from dsarsa.common.transport import Link, add_role_arguments
from dsarsa.slave.service import serve


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--k", type=int, required=True, help="the delay this slave assumes")
    add_role_arguments(p)
    p.add_argument(
        "--master-timeout",
        type=float,
        default=30.0,
        help="exit if the master is absent this many seconds (default %(default)s)",
    )


def main(args: argparse.Namespace) -> int:
    require(args.k >= 0, f"--k must be >= 0, got {args.k}")
    return serve(args.k, args.run_id, Link.from_args(args, f"slave-{args.k}"), args.master_timeout)
