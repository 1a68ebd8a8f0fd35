"""The `dsarsa` command. Each subcommand is a module with add_arguments(parser) and main(args)."""

from __future__ import annotations

import argparse
import importlib
import sys

from dsarsa.common.errors import EXIT_LOG, ConfigError
from dsarsa.common.fileio import LogSink
from dsarsa.common.provenance import describe
from dsarsa.deploy.argparser import ArgumentParser

#: subcommand -> (module, one-line help). Only the invoked command's module is imported.
COMMANDS = {
    "run": ("dsarsa.deploy.runcmd", "run a batch of experiments in one process tree, write FILE.json"),
    "up": ("dsarsa.deploy.up", "run a batch as router, env, master and slave processes on Zenoh"),
    "envsvc": ("dsarsa.deploy.envcmd", "the env service role (Zenoh)"),
    "master": ("dsarsa.deploy.mastercmd", "the master role (Zenoh); writes FILE.json"),
    "slave": ("dsarsa.deploy.slavecmd", "one slave role (Zenoh), --k K"),
    "router": ("dsarsa.deploy.router", "a Zenoh router session (no zenohd needed)"),
    "credentials": ("dsarsa.deploy.credcmd", "credentials for a role that joins from another host"),
    "figures": (
        "dsarsa.deploy.figures",
        "regenerate the paper's Figures 1-14 and the ablations, with CSVs, summary.json and the reproduction report",
    ),
    "plot": ("dsarsa.deploy.plotcmd", "draw results files of run/up as FIG.png, with FIG.csv beside it"),
    "replay": (
        "dsarsa.deploy.replaycmd",
        "re-derive a run's results from its journal (RUNDIR/journal.dsj) and check them against its results file",
    ),
}


class _Version(argparse.Action):
    """--version: the code's version, commit and Python, numpy and zenoh versions on one
    line, then exit 0 (read from metadata: no role and no zenoh is imported)."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(
            option_strings,
            dest,
            nargs=0,
            default=argparse.SUPPRESS,
            help="print the version, git commit and Python, numpy and zenoh versions, and exit",
        )

    def __call__(self, parser, namespace, values, option_string=None):
        print(describe())
        parser.exit(0)


def build_parser(command: str | None = None) -> ArgumentParser:
    """The parser; only `command`'s module is imported (the others are listed by name)."""
    p = ArgumentParser(
        prog="dsarsa",
        description="Reinforcement learning under control delay (Saito, Narisawa & Shinohara, ICAART 2012).",
    )
    p.add_argument("--version", action=_Version)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=ArgumentParser)
    sub.required = True
    for name, (module, help_text) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            importlib.import_module(module).add_arguments(sp)
        sp.set_defaults(_module=module)
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        argv = sys.argv[1:] if argv is None else argv
        command = next((a for a in argv if not a.startswith("-")), None)
        args = build_parser(command).parse_args(argv)
        rc = int(importlib.import_module(args._module).main(args) or 0)
        return EXIT_LOG if rc == 0 and LogSink.failed is not None else rc
    except ConfigError as exc:
        print(f"dsarsa: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
