"""`dsarsa router`: a Zenoh session in router mode, so no separate zenohd is needed.

It prints `ready <endpoints>` on stdout once listening, then serves until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import threading

from dsarsa.common.errors import ConfigError, require
from dsarsa.common.fileio import read_bounded
from dsarsa.common.transport import (
    WAKE,
    Link,
    add_session_arguments,
    log_zenoh,
    open_session,
    role_logger,
    watch_sessions,
)
from dsarsa.common.wire import MAX_NOTE, Keys, RouterNote, encode

MAX_POLICY = 4 << 20
"""Bytes: an access-control policy is a few KiB a slave."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p, mode="router")
    p.add_argument(
        "--run-id",
        help="the run whose master is told of each session that closes (dsarsa up passes it); "
        "without it the router only logs them",
    )
    p.add_argument(
        "--acl",
        metavar="POLICY.json",
        help="the run's access-control policy (dsarsa up writes one); needed with --credentials",
    )
    p.add_argument(
        "--limits",
        metavar="LIMITS.json",
        help="the run's rate limits, zenoh's downsampling rules (dsarsa up writes them): the most "
        "messages a second one session may put on each role key",
    )


def _read_json(path: str, flag: str, what: str):
    """The JSON of a small regular file named by `flag`; any failure one ConfigError."""
    data = read_bounded(path, MAX_POLICY, flag)
    try:
        return json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise ConfigError(f"{flag} {path!r}: cannot read {what} ({type(exc).__name__})") from None


def load_policy(path: str) -> dict:
    policy = _read_json(path, "--acl", "a policy")
    require(
        isinstance(policy, dict)
        and policy.get("enabled") is True
        and policy.get("default_permission") == "deny"
        and bool(policy.get("subjects")),
        f"--acl {path}: a policy must be a JSON object with enabled true, default_permission deny and its subjects",
    )
    return policy


def load_limits(path: str) -> list:
    limits = _read_json(path, "--limits", "rate limits")
    require(
        isinstance(limits, list) and all(isinstance(x, dict) and isinstance(x.get("rules"), list) for x in limits),
        f"--limits {path}: rate limits must be a JSON list of zenoh downsampling items, each with its rules",
    )
    return limits


def main(args: argparse.Namespace) -> int:
    require(args.listen or args.connect, "dsarsa router needs --listen ENDPOINT (or --connect)")
    require(
        not args.credentials or args.acl,
        "dsarsa router --credentials needs --acl POLICY.json: without one every holder of a "
        "run certificate could publish on every key",
    )
    require(not (args.insecure and args.acl), "--acl needs TLS: it names certificates (drop --insecure)")
    link = Link.from_args(args, "router", load_policy(args.acl) if args.acl else None)
    if args.limits:
        link = dataclasses.replace(link, limits=load_limits(args.limits))
    log = role_logger("router")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: stop.set())
    keys = Keys(args.run_id) if args.run_id else None
    log_zenoh()
    with open_session(link) as session:
        note = session.declare_publisher(keys.router_note) if keys is not None else None

        def tell(text: str) -> None:  # on zenoh's thread: one droppable put
            if note is not None and keys is not None:
                note.put(encode(keys.run_id, -1, RouterNote(text[:MAX_NOTE])))

        watching = watch_sessions(session, log, tell if note is not None else None)
        log.info("router up, listening on %s", ", ".join(args.listen))
        print("ready " + " ".join(args.listen), flush=True)
        while not stop.wait(WAKE):  # a bounded wait, so the handler gets to run
            pass
        watching.undeclare()
    log.info("router stopped")
    return 0
