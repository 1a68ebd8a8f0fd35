"""`dsarsa master`: the master role's command line. It builds what the master is given (the
resolved config, its world's sizes, the env replay a resumed master re-derives the env's
measurements with) and hands them to the service, dsarsa.master.service."""

from __future__ import annotations

import argparse

from dsarsa.common.transport import Link, add_role_arguments
from dsarsa.deploy.runargs import (
    add_master_arguments,
    add_run_arguments,
    check_out_path,
    config_from_args,
    master_options,
)
from dsarsa.envsvc.build import replay_env, world_spaces
from dsarsa.master.service import serve


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_run_arguments(p)
    add_role_arguments(p)
    add_master_arguments(p)
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the batch of the existing --journal: rebuild this master from it, "
        "and the env and slaves by replaying it to them (dsarsa up restarts a "
        "killed master so)",
    )


def main(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    spaces = world_spaces(cfg)  # the world's sizes, which Start tells the slaves
    opts = master_options(args, check_out_path(args.out), resume=args.resume)
    return serve(cfg, spaces, opts, args.run_id, Link.from_args(args, "master"), env_replay=replay_env)
