"""The one shared module that imports zenoh: sessions, the receive loop, liveliness, and
the link-latency intake.

Settings follow the issue's measurements on 2 cores: multicast scouting and gossip off,
`transport/unicast/lowlatency` on with QoS off, and a single-threaded runtime with
handover (ZENOH_RUNTIME, set here before zenoh is imported; the router overrides it).
Publishers block on congestion, since lock-step cannot lose a message. Subscribers deliver
into FifoChannels; pump threads move samples to one queue per role, and the role's single
loop takes them out with a timeout. No callback runs Python code.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import queue
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from common.errors import require
from common.wire import Drop, DropCounter

RUNTIME = ("(acc: (handover: app), net: (handover: app), rx: (handover: app), tx: (handover: app), "
           "app: (worker_threads: 1, max_blocking_threads: 2))")
USER_RUNTIME = "ZENOH_RUNTIME" in os.environ
os.environ.setdefault("ZENOH_RUNTIME", RUNTIME)

import zenoh  # noqa: E402  (after ZENOH_RUNTIME)

WAKE = 0.5
"""Longest single blocking wait of a receive loop, in seconds."""

LEASE_MS = 10000
"""transport/link/tx/lease: a stopped peer is noticed after about this long. Zenoh's default;
3 s expired busy links on the loaded 2-core machine (a SIGKILLed peer is seen at once)."""


def add_session_arguments(p: argparse.ArgumentParser, mode: str = "client") -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument("--mode", default=mode, choices=("client", "peer", "router"),
                   help="zenoh session mode (default %(default)s)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable)")


def session_config(mode: str, connect: list[str], listen: list[str]) -> "zenoh.Config":
    require(mode in ("client", "peer", "router"), f"--mode must be client, peer or router, got {mode!r}")
    require(mode != "client" or connect, "--mode client needs at least one --connect ENDPOINT")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/unicast/lowlatency", "true")
    conf.insert_json5("transport/unicast/qos/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    if mode != "router":
        # A client that starts before its router retries instead of failing.
        conf.insert_json5("connect/timeout_ms", "-1")
    return conf


@contextmanager
def open_session(mode: str, connect: list[str], listen: list[str]):
    with zenoh.open(session_config(mode, connect, listen)) as session:
        yield session


@dataclass(frozen=True, slots=True)
class Received:
    """One item of the inbox: data on `key`, or a liveliness change (alive True/False)."""

    key: str
    payload: bytes | None = None
    alive: bool | None = None


class Inbox:
    """All of a role's subscriptions, feeding one queue read by one loop.

    Zenoh delivers into a FifoChannel (a Rust channel: zenoh's own threads never wait for
    Python's GIL), and one pump thread per subscription moves samples from its channel's
    blocking `recv()` to the queue. With Python callbacks instead, a main thread blocked in
    `put` while holding the GIL stalled the session's receive path until the lease expired.
    """

    CAPACITY = 1 << 16

    def __init__(self, session):
        self.session = session
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self._handles = []
        self._threads: list[threading.Thread] = []

    def _pump(self, handle, liveliness: bool) -> None:
        put = self.queue.put
        try:
            for sample in handle:          # ends when the subscriber is undeclared
                put((liveliness, sample))
        except zenoh.ZError:
            return

    def _add(self, handle, liveliness: bool) -> None:
        self._handles.append(handle)
        t = threading.Thread(target=self._pump, args=(handle, liveliness), daemon=True,
                             name=f"pump-{len(self._handles)}")
        t.start()
        self._threads.append(t)

    def subscribe(self, key: str) -> None:
        self._add(self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(self.CAPACITY)), False)

    def watch(self, key: str) -> None:
        """Liveliness tokens under `key`, including those already present."""
        self._add(self.session.liveliness().declare_subscriber(
            key, zenoh.handlers.FifoChannel(self.CAPACITY), history=True), True)

    def get(self, timeout: float | None) -> Received | None:
        """The next item, or None once `timeout` seconds pass (None: wait for ever)."""
        try:
            liveliness, sample = (self.queue.get(timeout=timeout) if timeout is None or timeout > 0
                                  else self.queue.get_nowait())
        except queue.Empty:
            return None
        key = str(sample.key_expr)
        if liveliness:
            return Received(key, alive=sample.kind == zenoh.SampleKind.PUT)
        if sample.kind == zenoh.SampleKind.DELETE:
            return Received(key, payload=b"")
        return Received(key, payload=sample.payload.to_bytes())

    def close(self) -> None:
        """Undeclare every subscription and join its pump: a thread still inside zenoh when
        the interpreter exits aborts the process."""
        for h in reversed(self._handles):
            h.undeclare()
        for t in self._threads:
            t.join(timeout=2.0)
        self._handles.clear()
        self._threads.clear()


class Outbox:
    """Declared publishers, one per key."""

    def __init__(self, session):
        self.session = session
        self._pubs: dict[str, object] = {}

    def put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            # Lock-step needs every message: block on congestion (zenoh's default drops).
            pub = self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        pub.put(payload)

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()
        self._pubs.clear()


def declare_token(session, key: str):
    return session.liveliness().declare_token(key)


# -- link latency -----------------------------------------------------------------------
@dataclass(frozen=True)
class Latency:
    """--link-latency-ms D[:J]: hold each message D ms, ± J ms uniform jitter."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0

    @classmethod
    def parse(cls, text: str | None) -> "Latency":
        if not text:
            return cls()
        d, _, j = str(text).partition(":")
        try:
            out = cls(float(d), float(j) if j else 0.0)
        except ValueError:
            out = None
        require(out is not None, f"--link-latency-ms must be D or D:J in ms, got {text!r}")
        require(out.delay_ms >= 0 and 0 <= out.jitter_ms <= out.delay_ms,
                f"--link-latency-ms needs D >= 0 and 0 <= J <= D, got {text!r}")
        return out

    def __str__(self) -> str:
        return f"{self.delay_ms:g}:{self.jitter_ms:g}"

    @property
    def active(self) -> bool:
        return self.delay_ms > 0


class DelayedIntake:
    """The receiving end of a slow link: items come out D ± J ms after they went in, in
    order (a later item never overtakes an earlier one). Jitter is drawn from `rng`."""

    def __init__(self, latency: Latency, rng: np.random.Generator):
        self.latency = latency
        self.rng = rng
        self._held: collections.deque = collections.deque()
        self._last = 0.0

    def push(self, item, now: float) -> None:
        lat = self.latency
        d = lat.delay_ms + (self.rng.uniform(-lat.jitter_ms, lat.jitter_ms) if lat.jitter_ms else 0.0)
        self._last = max(self._last, now + d / 1000.0)
        self._held.append((self._last, item))

    def next_release(self) -> float | None:
        return self._held[0][0] if self._held else None

    def pop(self, now: float):
        """The oldest item whose time has come, or None."""
        if self._held and self._held[0][0] <= now:
            return self._held.popleft()[1]
        return None


class Receiver:
    """The role's receive loop: the inbox, with keys in `slow_keys` passed through a
    DelayedIntake when one is set."""

    def __init__(self, inbox: Inbox):
        self.inbox = inbox
        self.intake: DelayedIntake | None = None
        self.slow_keys: frozenset[str] = frozenset()

    def set_link(self, intake: DelayedIntake | None, slow_keys) -> None:
        self.intake, self.slow_keys = intake, frozenset(slow_keys)

    def get(self, deadline: float | None) -> Received | None:
        """The next item, or None at the monotonic `deadline` (None: no deadline)."""
        while True:
            now = time.monotonic()
            if self.intake is not None:
                item = self.intake.pop(now)
                if item is not None:
                    return item
                release = self.intake.next_release()
            else:
                release = None
            until = min(t for t in (deadline, release) if t is not None) \
                if (deadline is not None or release is not None) else None
            if until is not None and until <= now:
                if deadline is not None and deadline <= now:
                    return None
                continue
            # Waits are capped so a signal handler runs within WAKE s (signals may land on
            # a zenoh thread and leave this one blocked).
            item = self.inbox.get(WAKE if until is None else min(until - now, WAKE))
            if item is None:
                continue
            if self.intake is not None and item.key in self.slow_keys:
                self.intake.push(item, time.monotonic())
                continue
            return item

# -- what every role shares ---------------------------------------------------------------
def add_role_arguments(p: argparse.ArgumentParser, mode: str = "client") -> None:
    p.add_argument("--run-id", required=True, help="run namespace: keys are dsarsa/RUN_ID/...")
    add_session_arguments(p, mode)


def role_logger(name: str) -> logging.Logger:
    """A logger writing `time role level message` lines to stderr."""
    log = logging.getLogger(f"dsarsa.{name}")
    if not log.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter(f"%(asctime)s {name} %(levelname)s %(message)s"))
        log.addHandler(h)
        log.setLevel(logging.INFO)
        log.propagate = False
    return log


class DropLog:
    """A DropCounter that logs the first drop of each reason, then once per interval."""

    def __init__(self, log: logging.Logger, interval: float = 5.0):
        self.counter = DropCounter(interval)
        self.log = log

    def __call__(self, drop: Drop, key: str) -> None:
        if self.counter.add(drop.reason):
            self.log.warning("dropped a message on %s: %s (%s; %d %s drops so far)", key,
                             drop.reason, drop.detail, self.counter.counts[drop.reason], drop.reason)

    @property
    def counts(self) -> dict[str, int]:
        return dict(self.counter.counts)
