"""`dsarsa master`: the master role's command line (the role itself is dsarsa.master.service)."""

from __future__ import annotations

import argparse

from dsarsa.common.transport import Link, add_role_arguments
from dsarsa.deploy.runargs import (add_master_arguments, add_run_arguments, check_out_path,
                                   config_from_args, master_options)
from dsarsa.master.service import serve


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_run_arguments(p)
    add_role_arguments(p)
    add_master_arguments(p)
    p.add_argument("--resume", action="store_true",
                   help="continue the batch of the existing --journal: rebuild this master from it, "
                        "and the env and slaves by replaying it to them (dsarsa up restarts a "
                        "killed master so)")


def main(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    opts = master_options(args, check_out_path(args.out), resume=args.resume)
    return serve(cfg, opts, args.run_id, Link.from_args(args, "master"))
