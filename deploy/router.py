"""`dsarsa router`: a Zenoh session in router mode, so no separate zenohd is needed.

It prints `ready <endpoints>` on stdout once listening, then serves until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import os
import signal
import threading

from dsarsa.common.errors import require
from dsarsa.common.transport import USER_RUNTIME, WAKE, add_session_arguments, open_session, role_logger

#: The router serves every link: with the roles' single-worker runtime, one slow client's
#: socket stalled the whole router until the leases expired.
ROUTER_RUNTIME = ("(app: (worker_threads: 2), net: (worker_threads: 2), rx: (worker_threads: 2), "
                  "tx: (worker_threads: 2))")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p, mode="router")


def main(args: argparse.Namespace) -> int:
    require(args.listen or args.connect, "dsarsa router needs --listen ENDPOINT (or --connect)")
    log = role_logger("router")
    if not USER_RUNTIME:
        os.environ["ZENOH_RUNTIME"] = ROUTER_RUNTIME   # read by zenoh when the session opens
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: stop.set())
    with open_session(args.mode, args.connect, args.listen):
        log.info("router up, listening on %s", ", ".join(args.listen))
        print("ready " + " ".join(args.listen), flush=True)
        while not stop.wait(WAKE):   # a bounded wait, so the handler gets to run
            pass
    log.info("router stopped")
    return 0

