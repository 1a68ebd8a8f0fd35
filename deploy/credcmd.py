"""`dsarsa credentials issue`: a bundle (the run's CA, a certificate naming one role, its
key) for a role that joins a run from another host: one slave (--k K) or a slave process
hosting a group (--k LO-HI)."""

from __future__ import annotations

import argparse
from pathlib import Path

from dsarsa.common.credentials import FOLDER, Authority, role_name
from dsarsa.common.errors import require
from dsarsa.common.roles import parse_slaves


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", parser_class=type(p))
    sub.required = True
    issue = sub.add_parser("issue", help="write a role's bundle from a run folder's CA")
    issue.add_argument(
        "--run",
        required=True,
        metavar="RUNDIR",
        help="the run folder whose CA signs it (dsarsa up made it; see its first lines)",
    )
    issue.add_argument("--role", required=True, help="slave, env, master or router")
    issue.add_argument(
        "--k",
        metavar="K|LO-HI",
        help="with --role slave: the slave's delay k, or LO-HI for one process hosting the "
        "slaves LO..HI (`dsarsa slave --k LO-HI`; common name slaves-LO-HI, its keys only)",
    )
    issue.add_argument(
        "--host", action="append", default=[], help="router only: an address the roles dial (repeatable)"
    )
    issue.add_argument(
        "--out", required=True, metavar="BUNDLE", help="where to write it (mode 0600: it holds a private key)"
    )


def main(args: argparse.Namespace) -> int:
    name = role_name(args.role, None if args.k is None else parse_slaves(args.k))
    run = Path(args.run)
    require(
        (run / FOLDER / "ca.pem").is_file(),
        f"--run {args.run!r} holds no credentials ({FOLDER}/ca.pem): start the run with "
        "`dsarsa up` first, or name its run folder",
    )
    require(not args.host or name == "router", f"--host applies only to --role router, got {args.host}")
    out = Path(args.out)
    require(out.parent.is_dir() if str(out.parent) else True, f"--out folder {str(out.parent)!r} does not exist")
    require(
        not out.exists() and not out.is_symlink() or out.is_file() and not out.is_symlink(),
        f"--out {args.out!r} exists and is not a regular file",
    )
    for host in args.host:
        require(
            host not in ("", "0.0.0.0", "::") and all(c.isalnum() or c in ".-:" for c in host),
            f"--host must be an address or a name the roles dial, got {host!r}",
        )
    bundle = Authority.open(run).issue(name, tuple(args.host))
    bundle.check(name)
    bundle.save(out)
    print(f"wrote {out}: credentials of {name!r} from the CA of {run} (mode 0600)")
    return 0
