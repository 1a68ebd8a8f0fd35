"""`dsarsa slave --k K` (one slave) or `--k LO-HI` (the slaves LO..HI in one process): a
slave process's command line. It turns the flags into the slave service's settings (its
ks and link) and hands them to dsarsa.slave.service; the learners themselves are built
from the master's Start."""

from __future__ import annotations

import argparse

from dsarsa.common.errors import require
from dsarsa.common.roles import parse_slaves, slaves_name
from dsarsa.common.transport import Link, add_role_arguments
from dsarsa.slave.service import serve


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--k",
        required=True,
        metavar="K|LO-HI",
        help="the delay this slave assumes, or LO-HI: the slaves LO, LO+1, ..., HI in this one "
        "process (one session; to the master each is a slave of its own); its credentials "
        "name slave-K or slaves-LO-HI",
    )
    add_role_arguments(p)
    p.add_argument(
        "--master-timeout",
        type=float,
        default=30.0,
        help="exit if the master is absent this many seconds (default %(default)s)",
    )


def main(args: argparse.Namespace) -> int:
    ks = parse_slaves(args.k)
    require(args.master_timeout > 0, f"--master-timeout must be > 0, got {args.master_timeout}")
    return serve(ks, args.run_id, Link.from_args(args, slaves_name(ks)), args.master_timeout)
