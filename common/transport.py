"""The one shared module that imports zenoh: sessions, the receive loop, liveliness, and the
link-latency intake.

Every session has multicast scouting and gossip off (the roles dial explicit endpoints),
zenoh's queued transport (lowlatency off, QoS on: zenoh's defaults) and a single-threaded
runtime with handover; the router's has two workers per pool (ZENOH_RUNTIME, which zenoh
reads once, when a process's first session opens). Publishers drop on congestion and are not
express, so messages batch; the master resends a step message whose answers are missing, so
a drop costs --resend-ms. The queued transport is the one whose congestion control holds:
the low-latency one writes to the socket in the router's forwarding path whatever the
congestion control, so a slow link can wedge the router for a whole lease
(tests/bench/bench_stall.py shows it at kmax 31).

Each role's step messages arrive on one subscription whose FifoChannel the role's loop reads
itself; control and liveliness come through pump threads that wake that loop (see Inbox). No
callback runs Python code.
"""

from __future__ import annotations

import argparse
import base64
import collections
import json
import logging
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass

import zenoh

from dsarsa.common.access import check_endpoint, endpoint_host
from dsarsa.common.credentials import Bundle
from dsarsa.common.errors import ConfigError, require
from dsarsa.common.fileio import LogSink
from dsarsa.common.link import DelayedIntake
from dsarsa.common.wire import MAX_MESSAGE, Drop

RUNTIME = (
    "(acc: (handover: app), net: (handover: app), rx: (handover: app), tx: (handover: app), "
    "app: (worker_threads: 1, max_blocking_threads: 2))"
)
#: The router serves every link: on the roles' single worker, one client whose socket
#: does not drain (a close that lingers on unsent data) would stall the whole router.
ROUTER_RUNTIME = (
    "(app: (worker_threads: 2), net: (worker_threads: 2), rx: (worker_threads: 2), tx: (worker_threads: 2))"
)
USER_RUNTIME = os.environ.get("ZENOH_RUNTIME")
"""The user's ZENOH_RUNTIME, if any: it replaces the role's."""

CONNECT_S = 60
"""Seconds a role keeps trying to reach its router before it gives up with the reason."""

WAKE = 0.5
"""Longest single blocking wait of a receive loop, in seconds."""

LEASE_MS = 10000
"""transport/link/tx/lease: a stopped peer is noticed after about this long. Zenoh's default;
a lease of 3 s expires busy links on a loaded 2-core machine (a SIGKILLed peer is seen at once)."""


def add_session_arguments(p: argparse.ArgumentParser, mode: str = "client") -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument(
        "--mode", default=mode, choices=("client", "peer", "router"), help="zenoh session mode (default %(default)s)"
    )
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tls/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on (repeatable)"
    )
    g.add_argument(
        "--credentials",
        metavar="BUNDLE",
        help="this role's credentials (CA, certificate, key), e.g. from "
        "`dsarsa credentials issue`; needed unless --insecure",
    )
    g.add_argument(
        "--insecure",
        action="store_true",
        help="plain TCP, no authentication, no access control (benchmarks, debugging)",
    )


#: The command that runs each role (a slave's role is slave-K).
COMMANDS = {"router": "router", "env": "envsvc", "master": "master"}


@dataclass(frozen=True)
class Link:
    """How a role joins the bus: its zenoh mode and endpoints, and either its credentials
    (TLS with mutual authentication) or none (--insecure, plain TCP). A router also holds
    the run's access-control policy."""

    mode: str
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    credentials: Bundle | None = None
    access: dict | None = None
    limits: list | None = None  # a router's downsampling rules (common.access.rate_limits)

    def __post_init__(self) -> None:
        require(self.mode in ("client", "peer", "router"), f"--mode must be client, peer or router, got {self.mode!r}")
        require(self.mode != "client" or bool(self.connect), "--mode client needs at least one --connect ENDPOINT")
        for e in (*self.connect, *self.listen):
            check_endpoint(e, secure=self.credentials is not None)

    @classmethod
    def from_args(cls, args: argparse.Namespace, role: str, access: dict | None = None) -> Link:
        """The link of a role's flags: `--credentials` checked for `role` (its common name),
        or `--insecure`; one of the two is needed."""
        require(
            bool(args.credentials) != bool(args.insecure),
            f"dsarsa {COMMANDS.get(role, 'slave')} needs --credentials BUNDLE or, to run without "
            "authentication and encryption, --insecure (got " + ("both" if args.credentials else "neither") + ")",
        )
        bundle = None
        if args.credentials:
            bundle = Bundle.load(args.credentials)
            hosts = [endpoint_host(e) for e in args.listen] if role == "router" else [None]
            for host in hosts:
                bundle.check(role, host)
        return cls(args.mode, tuple(args.connect), tuple(args.listen), bundle, access)


def _b64(pem: bytes) -> str:
    return json.dumps(base64.b64encode(pem).decode())


def session_config(link: Link) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(link.mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(link.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(link.listen)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    # transport/unicast/lowlatency stays off (and QoS on): zenoh's queued transport.
    conf.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    # A message larger than the codec accepts is refused by zenoh before it is assembled.
    conf.insert_json5("transport/link/rx/max_message_size", str(2 * MAX_MESSAGE))
    if link.mode != "router":
        # A client that starts before its router retries, for CONNECT_S at most.
        conf.insert_json5("connect/timeout_ms", str(CONNECT_S * 1000))
        # A client whose router died redials every 0.1-0.5 s (zenoh's default backs off
        # to 4 s), so it is back about as soon as a restarted router listens; its tokens,
        # subscribers and publishers come back with it. One object: the keys alone are refused.
        conf.insert_json5("connect/retry", "{period_init_ms: 100, period_max_ms: 500, period_increase_factor: 2}")
    b = link.credentials
    if b is not None:
        side = "listen" if link.mode == "router" else "connect"
        conf.insert_json5("transport/link/protocols", '["tls"]')
        conf.insert_json5("transport/link/tls/root_ca_certificate_base64", _b64(b.ca))
        conf.insert_json5(f"transport/link/tls/{side}_certificate_base64", _b64(b.cert))
        conf.insert_json5(f"transport/link/tls/{side}_private_key_base64", _b64(b.key))
        conf.insert_json5("transport/link/tls/enable_mtls", "true")
        conf.insert_json5("transport/link/tls/verify_name_on_connect", "true")
        # close_link_on_expiration stays off: zenoh 1.10.2 panics ("handle should be set")
        # in its expiration task whenever a link closes under the low-latency transport, and
        # the queued transport is not known to be free of it.
    if link.mode == "router":
        router_settings(conf, link.limits)
    if link.access is not None:
        # Sessions: one a role, and slack for a restart; one certificate cannot open hundreds.
        conf.insert_json5("transport/unicast/max_sessions", str(len(link.access["subjects"]) + 8))
        try:
            conf.insert_json5("access_control", json.dumps(link.access))
        except zenoh.ZError as exc:
            raise ConfigError(f"--acl: zenoh refuses the policy: {exc}") from None
    return conf


BLOCK_CLOSE_US = 1_000_000
"""µs: how long the router waits to queue a blocking message (a declaration, a token) to
a session that does not drain before it closes that session (zenoh's default is 5 s)."""


def router_settings(conf: zenoh.Config, limits: list | None) -> None:
    """What keeps one session from stalling the router for the others: every put a
    session sends is forwarded as droppable, whatever its publisher asked (a blocking
    flood would otherwise hold the router's forwarding until the receiver's link is
    closed); a session that does not drain is closed after BLOCK_CLOSE_US; and with
    `limits`, each role key is held to its rate (downsampling)."""
    conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close", str(BLOCK_CLOSE_US))
    overwrite = {"id": "drop", "flows": ["ingress"], "messages": ["put", "delete"], "key_exprs": ["**"]}
    conf.insert_json5("qos/network", json.dumps([{**overwrite, "overwrite": {"congestion_control": "drop"}}]))
    if limits:
        try:
            conf.insert_json5("downsampling", json.dumps(limits))
        except zenoh.ZError as exc:
            raise ConfigError(f"--limits: zenoh refuses the rate limits: {exc}") from None


def log_zenoh(level: str = "warn") -> None:
    """zenoh's own log (a session it closes, a link it refuses) at `level` or RUST_LOG's,
    without colour, on stderr: the role's log. Once per process, before its session."""
    os.environ.setdefault("NO_COLOR", "1")
    zenoh.init_log_from_env_or(level)


def watch_sessions(session, log: logging.Logger, closed: Callable[[str], None] | None = None):
    """Logs each session that opens or closes a link to this one, by its certificate's
    common name (or "no certificate"), zenoh id and address, and tells `closed` of each
    close; the listener, kept while it is wanted."""

    def seen(event) -> None:
        link = event.link
        who = link.auth_identifier or "no certificate"
        what = "opened" if event.kind == zenoh.SampleKind.PUT else "closed"
        text = f"session of {who} {what} (zid {link.zid}, {link.dst})"
        log.info("%s", text)
        if closed is not None and what == "closed":
            closed(text)

    return session.info.declare_link_events_listener(seen)


def _open(conf: zenoh.Config, runtime: str):
    """zenoh.open in a helper thread, the main thread waiting in short joins: a role
    still dialling its router (up to CONNECT_S) ends at once on SIGTERM or Ctrl-C, which
    Python runs only between bytecodes of the main thread. ZENOH_RUNTIME is `runtime`
    while it opens and as it was afterwards, so that no process this one starts takes a
    role's runtime for its user's."""
    got: dict = {}
    before = os.environ.get("ZENOH_RUNTIME")
    os.environ["ZENOH_RUNTIME"] = runtime

    def dial() -> None:
        try:
            got["session"] = zenoh.open(conf)
        except BaseException as exc:  # handed to the main thread
            got["error"] = exc

    t = threading.Thread(target=dial, name="zenoh-open", daemon=True)
    t.start()
    try:
        while t.is_alive():
            t.join(0.1)
    finally:
        if before is None:
            os.environ.pop("ZENOH_RUNTIME", None)
        else:
            os.environ["ZENOH_RUNTIME"] = before
    if "error" in got:
        raise got["error"]
    return got["session"]


@contextmanager
def open_session(link: Link):
    try:
        runtime = USER_RUNTIME or (ROUTER_RUNTIME if link.mode == "router" else RUNTIME)
        session = _open(session_config(link), runtime)
    except zenoh.ZError as exc:
        where = ", ".join(link.connect or link.listen)
        raise ConfigError(
            f"cannot join the bus at {where} within {CONNECT_S} s: no router there, "
            "or it refused this role's credentials (another run's CA?) "
            f"[{str(exc)[:80]}]"
        ) from None
    with session:
        yield session


@dataclass(slots=True)
class Received:
    """One item of the inbox: data on `key`, or a liveliness change (alive True/False).
    Not frozen: a frozen dataclass costs several times as much to build, once a message."""

    key: str
    payload: bytes = b""  # b"" for a liveliness change
    alive: bool | None = None


class _Alarm(threading.Thread):
    """Wakes an Inbox's blocked `recv()` by a session-local put on its wake key: at the
    time last asked for, and at least every WAKE s (so signal handlers get to run).

    Asking for a time later than the next wake costs one comparison, so a lock-step loop
    with second-long deadlines never touches the lock on its way to `recv()`."""

    def __init__(self, ring):
        super().__init__(daemon=True, name="inbox-alarm")
        self.ring = ring
        self.at = time.monotonic() + WAKE
        self.closed = False
        self.cond = threading.Condition()

    def request(self, t: float) -> None:
        if t < self.at:
            with self.cond:
                if t < self.at:
                    self.at = t
                    self.cond.notify()

    def run(self) -> None:
        while True:
            with self.cond:
                if self.closed:
                    return
                now = time.monotonic()
                if now < self.at:
                    self.cond.wait(self.at - now)
                    continue
                self.at = now + WAKE
            # Rung outside the lock: the wake put blocks while the loop's channel is full
            # (a flood), and the loop must still get the lock in request() to drain it.
            self.ring()

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify()
        self.join(timeout=2.0)


class Inbox:
    """A role's receive path: one data subscription read directly by the role's loop.

    The data subscription delivers into a FifoChannel (a Rust channel: zenoh's own threads
    never wait for Python's GIL) whose blocking `recv()` the loop calls itself, so a step's
    message costs one thread wake-up, as in the bare fan-out. Rare traffic (control keys
    in `side`, liveliness in `watch`) is moved by one pump thread per subscription into a
    side queue; the pump then rings the wake key, a session-local put that the data
    subscription receives, so the loop leaves `recv()` and takes the side items. Deadlines
    ring the same key from an alarm thread. Samples on the wake key carry no message: the
    loop only re-checks its side queue and deadline (anyone publishing there wakes it,
    nothing more).
    """

    CAPACITY = 1 << 16

    def __init__(self, session, key: str, wake_key: str):
        self.session = session
        self.wake_key = wake_key
        self._data = session.declare_subscriber(key, zenoh.handlers.FifoChannel(self.CAPACITY))
        self._wake = session.declare_publisher(wake_key, allowed_destination=zenoh.Locality.SESSION_LOCAL)
        self._side: queue.SimpleQueue = queue.SimpleQueue()
        self._pending: collections.deque[Received] = collections.deque()
        self._handles: list[zenoh.Subscriber] = []
        self._threads: list[threading.Thread] = []
        self._alarm = _Alarm(self.ring)
        self._alarm.start()

    def ring(self) -> None:
        """Wake the loop out of `recv()` (any thread)."""
        try:
            self._wake.put(b"")
        except zenoh.ZError:
            return  # closing: the loop is not waiting any more

    def _pump(self, handle, liveliness: bool) -> None:
        put = self._side.put
        try:
            for sample in handle:  # ends when the subscriber is undeclared
                put((liveliness, sample))
                self.ring()
        except zenoh.ZError:
            return

    def _add(self, handle, liveliness: bool) -> None:
        self._handles.append(handle)
        t = threading.Thread(
            target=self._pump, args=(handle, liveliness), daemon=True, name=f"pump-{len(self._handles)}"
        )
        t.start()
        self._threads.append(t)

    def side(self, key: str) -> None:
        """Rare data on `key` (control messages), through a pump thread."""
        self._add(self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(self.CAPACITY)), False)

    def watch(self, key: str) -> None:
        """Liveliness tokens under `key`, including those already present."""
        self._add(
            self.session.liveliness().declare_subscriber(key, zenoh.handlers.FifoChannel(self.CAPACITY), history=True),
            True,
        )

    @staticmethod
    def _received(sample, key: str, liveliness: bool = False) -> Received:
        if liveliness:
            return Received(key, alive=sample.kind == zenoh.SampleKind.PUT)
        return Received(key, sample.payload.to_bytes())  # a DELETE's payload is b""

    def _take_side(self) -> None:
        """Side items after every data sample already in the channel: a control message
        published after a step message (same publisher, same link) is handled after it."""
        while (sample := self._data.try_recv()) is not None:
            key = str(sample.key_expr)
            if key != self.wake_key:
                self._pending.append(self._received(sample, key))
        while True:
            try:
                liveliness, sample = self._side.get_nowait()
            except queue.Empty:
                return
            self._pending.append(self._received(sample, str(sample.key_expr), liveliness))

    def get(self, deadline: float | None) -> Received | None:
        """The next item, or None at the monotonic `deadline` (None: wait for ever)."""
        pending, wake_key = self._pending, self.wake_key
        while True:
            if pending:
                return pending.popleft()
            if not self._side.empty():
                self._take_side()
                continue
            if deadline is not None:
                if time.monotonic() >= deadline:
                    return None
                self._alarm.request(deadline)
            sample = self._data.recv()
            key = str(sample.key_expr)
            if key != wake_key:
                return self._received(sample, key)

    def close(self) -> None:
        """Undeclare every subscription and join its thread: a thread still inside zenoh
        when the interpreter exits aborts the process."""
        self._alarm.close()
        for h in reversed(self._handles):
            h.undeclare()
        for t in self._threads:
            t.join(timeout=2.0)
        self._handles.clear()
        self._threads.clear()
        self._wake.undeclare()
        self._data.undeclare()


class Outbox:
    """Declared publishers, one per key."""

    def __init__(self, session):
        self.session = session
        self._pubs: dict[str, zenoh.Publisher] = {}

    def put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            # Drop on congestion (after wait_before_drop, 1 ms): the master resends a step
            # whose answers are missing. Not express: an express message is a batch of its
            # own and a link's queue holds 2 batches, so at kmax 31 express messages are
            # dropped at nearly every step (DROP: a resend storm) or block a link until it
            # is closed (BLOCK, after block/wait_before_close, 5 s).
            pub = self._pubs[key] = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
        pub.put(payload)

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()
        self._pubs.clear()


def declare_token(session, key: str):
    return session.liveliness().declare_token(key)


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
        if self.intake is None:
            return self.inbox.get(deadline)
        while True:
            now = time.monotonic()
            item = self.intake.pop(now)
            if item is not None:
                return item
            if deadline is not None and deadline <= now:
                return None
            release = self.intake.next_release()
            until = deadline if release is None else release if deadline is None else min(deadline, release)
            item = self.inbox.get(until)
            if item is None:
                continue
            if item.key in self.slow_keys:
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
        h = LogSink(sys.stderr)
        h.setFormatter(logging.Formatter(f"%(asctime)s {name} %(levelname)s %(message)s"))
        log.addHandler(h)
        log.setLevel(logging.INFO)
        log.propagate = False
    return log


class DropCounter:
    """Counts drops per reason and says when one deserves a log line (rate-limited)."""

    def __init__(self, interval: float = 5.0, clock: Callable[[], float] = time.monotonic):
        self.counts: dict[str, int] = {}
        self.interval = interval
        self.clock = clock
        self._logged: dict[str, float] = {}

    def add(self, reason: str) -> bool:
        """Count one drop; True when the caller should log it (first, then once an interval)."""
        self.counts[reason] = self.counts.get(reason, 0) + 1
        now = self.clock()
        last = self._logged.get(reason)
        if last is None or now - last >= self.interval:
            self._logged[reason] = now
            return True
        return False

    @property
    def total(self) -> int:
        return sum(self.counts.values())


class DropLog:
    """A DropCounter that logs the first drop of each reason, then once per interval."""

    def __init__(self, log: logging.Logger, interval: float = 5.0):
        self.counter = DropCounter(interval)
        self.log = log

    def __call__(self, drop: Drop, key: str) -> None:
        if self.counter.add(drop.reason):
            self.log.warning(
                "dropped a message on %s: %s (%s; %d %s drops so far)",
                key,
                drop.reason,
                drop.detail,
                self.counter.counts[drop.reason],
                drop.reason,
            )

    @property
    def counts(self) -> dict[str, int]:
        return dict(self.counter.counts)
