"""`dsarsa envsvc`: the env role's command line. It turns the flags into the env service's
settings (its link, real-time tick and link latency) and hands them to
dsarsa.envsvc.service; the world itself is built from the master's Start."""

from __future__ import annotations

import argparse

from dsarsa.common.link import Latency
from dsarsa.common.transport import Link, add_role_arguments
from dsarsa.envsvc.service import serve


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_role_arguments(p)
    p.add_argument(
        "--tick-ms", type=float, default=0.0, help="real-time mode: advance every T ms (default 0: lock-step)"
    )
    p.add_argument(
        "--link-latency-ms", default=None, metavar="D[:J]", help="hold each message from the master D ms (± J, seeded)"
    )
    p.add_argument(
        "--master-timeout",
        type=float,
        default=30.0,
        help="exit if the master is absent this many seconds (default %(default)s)",
    )


def main(args: argparse.Namespace) -> int:
    latency = Latency.parse(args.link_latency_ms)
    return serve(args.run_id, Link.from_args(args, "env"), args.tick_ms, latency, args.master_timeout)
