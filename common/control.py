"""The control half that the env service and the slaves share: sending, and the handling
of Start and Stop. No zenoh: a role passes its outbox, logger and drop log in."""

from __future__ import annotations

import logging

from dsarsa.common.config import RunConfig
from dsarsa.common.protocols import Drops, Out
from dsarsa.common.wire import Drop, DropReport, Keys, Limits, Message, Ready, Start, Stop, decode, encode


class ControlRole:
    """What the env service and the slaves share: sending, and the control half of their
    message handling (decode, Start, Stop). A subclass sets keys, out, run, limits, drop,
    log, role ('env' or 'slave'), k, and defines on_start(run, start)."""

    role: str
    k: int = 0
    keys: Keys
    out: Out
    run: int
    limits: Limits | None
    drop: Drops
    log: logging.Logger

    def on_start(self, run: int, start: Start) -> None:
        """Build the role's core for run `run` from `start` (each subclass defines it)."""
        raise NotImplementedError

    def send(self, key: str, body) -> None:
        self.out.put(key, encode(self.keys.run_id, self.run, body))

    @property
    def member(self) -> str:
        """Its name under the master's ready/ and report/ keys: env or slave/K."""
        return self.role if self.role == "env" else f"{self.role}/{self.k}"

    def hello(self) -> None:
        """Ready: the answer to Start, sent again to a resent Start."""
        self.send(self.keys.ready(self.member), Ready(self.role, self.k))

    def start_config(self, run: int, start: Start, built: bool) -> RunConfig | None:
        """The resolved config of a Start, or None when a resent Start of the run already
        built (`built`) was answered again. A bad config raises, and admit() counts any
        exception of on_start as a "config" drop: on_start must change nothing before its
        core is built."""
        if built and run == self.run:
            self.hello()
            return None
        return RunConfig.from_dict(start.config).resolve()

    def admit(self, key: str, payload: bytes):
        """Decode one message and answer Start and Stop. Returns ("stop", None) when the
        role should exit, (None, None) when nothing is left to do, else (None, message)."""
        return self.admit_message(key, decode(payload, self.keys.run_id, self.limits))

    def admit_message(self, key: str, got: Message | Drop):
        """admit() of a message decoded already, with this role's limits."""
        if isinstance(got, Drop):
            self.drop(got, key)
            return None, None
        body = got.body
        if key == self.keys.start and isinstance(body, Start):
            try:
                self.on_start(got.run, body)
            except Exception as exc:  # a config from the wire this role cannot build
                self.drop(Drop("config", f"{type(exc).__name__}: {exc}"), key)
            return None, None
        if key == self.keys.stop and isinstance(body, Stop):
            self.log.info("stop: %s", body.reason)
            self.send(self.keys.report(self.member), DropReport(self.role, self.k, self.drop.counts))
            return "stop", None
        return None, got
