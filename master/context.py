"""What the master protocol's parts share: the messages to send, the event record, the
roster (who is present, who takes part) and the current run. No I/O: the zenoh shell
drains the messages, the events to log and the lines for stdout."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Protocol

from dsarsa.common.config import RunConfig
from dsarsa.common.protocols import Drops, Spaces
from dsarsa.common.wire import Keys, Limits, Start, encode
from dsarsa.master.core import MasterCore
from dsarsa.master.options import MasterOptions

MAX_EVENTS = 100
"""Events kept in the results: the first and the last MAX_EVENTS; the rest are counted."""

ENV = ("env", 0)
"""The env service's entry in the roster's presence set."""


class Abort(Exception):
    """The run cannot go on; the message says why."""


class Phase(Protocol):
    """A part of the master protocol: it takes messages (body None: an input handled
    elsewhere, a liveliness change or a dropped message) and the time, says when it next
    needs the time, and whether it is over (it may raise Abort)."""

    @property
    def wake(self) -> float: ...

    def on_message(self, key: str, body, now: float) -> None: ...

    def on_time(self, now: float) -> None: ...

    def over(self, now: float) -> bool: ...


class Journal(Protocol):
    """Where the protocol journals the batch (common.journal's JournalWriter): every step
    before its command is emitted. A failed write raises, and the shell ends the batch."""

    size: int

    def run(self, run: int, seed: int) -> None: ...

    def episode(self, episode: int) -> None: ...

    def step(self, fb, proposals, chosen) -> None: ...

    def end(self, run: int, steps: int, episodes: int) -> None: ...


class Idle:
    """The phase before the protocol begins: it never needs the time and is never over."""

    wake = float("inf")

    def on_message(self, key: str, body, now: float) -> None:
        pass

    def on_time(self, now: float) -> None:
        pass

    def over(self, now: float) -> bool:
        return False


class Events:
    """The batch's events, bounded (the first and the last MAX_EVENTS), with the new ones
    for the shell to log and the lines it prints on stdout for dsarsa up."""

    def __init__(self):
        self.first: list[str] = []
        self.last: deque[str] = deque(maxlen=MAX_EVENTS)
        self.dropped = 0
        self.fresh: list[str] = []  # not yet logged (warnings)
        self.notes: list[str] = []  # not yet logged (information)
        self.lines: list[str] = []  # not yet printed

    def add(self, where: str, text: str) -> None:
        self.fresh.append(text)
        line = f"{where}: {text}"
        if len(self.first) < MAX_EVENTS:
            self.first.append(line)
        else:
            self.dropped += len(self.last) == MAX_EVENTS
            self.last.append(line)

    @property
    def kept(self) -> list[str]:
        return self.first + list(self.last)


@dataclass
class Roster:
    """Who is present (liveliness tokens) and who takes part in the current run."""

    present: set[tuple[str, int]] = field(default_factory=set)
    saw_self: bool = False  # this master's own token seen: its loss means the router's
    members: set[int] = field(default_factory=set)  # slaves taking part in the current run
    lost: dict[int, float] = field(default_factory=dict)  # members lost mid-run, awaited: since when
    rejoining: set[int] = field(default_factory=set)  # sent Start mid-run, awaiting their Ready
    env_lost: float | None = None  # since when the env is gone or rejoining
    env_rejoining: bool = False  # sent Start mid-run, awaiting its Ready
    joins: int = 0  # slaves taken back into a run so far (a step's silence counts from the last)

    def gone(self, what: str) -> str:
        """What vanished, or the router if this master's own token vanished with it."""
        if ("master", 0) in self.present or not self.saw_self:
            return what
        return "the router is gone (this master's own liveliness token vanished with every other)"


class Context:
    """The master's shared state: its settings, the outgoing messages, the events, the
    roster, and the run under way (its index, seed and core)."""

    def __init__(self, cfg: RunConfig, spaces: Spaces, keys: Keys, opts: MasterOptions, drop: Drops):
        self.cfg, self.spaces, self.keys, self.opts, self.drop = cfg, spaces, keys, opts, drop
        self.ks: list[int] = list(cfg.slave_ks)
        self.prop_keys = {k: keys.proposal(k) for k in self.ks}
        self.limits = Limits(spaces.n_states, spaces.n_actions, max(self.ks), cfg.ack)
        self.resend = opts.resend_ms / 1000.0
        self.waits = opts.on_slave_loss == "wait"
        self.rejoins = opts.journal is not None and self.waits  # a lost env is waited for
        self.outgoing: list[tuple[str, bytes]] = []
        self.events = Events()
        self.roster = Roster()
        self.run = -1
        self.run_seed: int | None = None
        self.core: MasterCore | None = None
        self.in_run = False  # between the run's first request and its last observation
        self.stopping = False
        self.resent = 0  # step messages sent again (answers missing)
        self.resent_steps: deque[tuple[int, int]] = deque(maxlen=64)  # feedback resent
        self.reports: dict[str, dict] = {}  # each role's DropReport: slaveK or env -> counts
        self.quiet_since: float | None = None  # since when an awaited answer has not come, roles present
        self.restart_asked = float("-inf")  # when a router restart was last asked for
        self.last_heard = 0.0  # when the last message of the bus came (duplicates and drops included)

    def send(self, key: str, body) -> None:
        # A Stop before the first run carries run 0: every role's decode admits it.
        self.outgoing.append((key, encode(self.keys.run_id, max(self.run, 0), body)))

    def event(self, text: str) -> None:
        step = self.core.steps if self.run >= 0 and self.core is not None else 0
        self.events.add(f"run {self.run} step {step}", text)

    def say(self, line: str) -> None:
        """A line on stdout, where dsarsa up reads the master."""
        self.events.lines.append(line)

    def silent(self, now: float, since: float, what: str) -> None:
        """Nothing awaited has come since `since` (`what` says what), though its roles'
        tokens are present: the bus may be wedged rather than a role gone. Without a journal
        to rejoin from, or under skip, the run ends. Under wait with a journal the master
        waits on, resending, and asks dsarsa up to restart the router, the one process
        every message passes through (the roles then rejoin from the journal); the run ends
        once the silence has lasted --rejoin-timeout."""
        if not self.rejoins:
            raise Abort(what)
        if self.quiet_since is None:
            self.quiet_since = since
        quiet = now - self.quiet_since
        if quiet >= self.opts.rejoin_timeout:
            raise Abort(
                f"{what}; the bus stayed silent for {quiet:.0f} s (--rejoin-timeout {self.opts.rejoin_timeout:g}) "
                "with every role present"
            )
        if now - self.restart_asked >= self.opts.env_timeout:  # once every --env-timeout
            self.restart_asked = now
            self.event(f"{what}, with every role present: waiting on (--on-slave-loss wait); restart the router")
            self.say("restart router")

    def heard(self) -> None:
        """An awaited answer came: the bus is not silent."""
        self.quiet_since = None

    def resend_at(self, deadline: float, now: float) -> float:
        """When to send an awaited message again: --resend-ms from now, not past the deadline."""
        return min(deadline, now + self.resend)

    def start_message(self, seed: int) -> Start:
        """Start for run seed `seed`: the config, and the world's sizes for the slaves."""
        sp = self.spaces
        return Start(seed, self.cfg.to_dict(), (sp.n_states, sp.n_actions, sp.r_max))

    def send_start(self) -> None:
        """Start for the current run, to a role that (re)joins it mid-run (the others
        answer it again from their cache)."""
        assert self.run_seed is not None, "a role (re)joins a run under way"
        self.send(self.keys.start, self.start_message(self.run_seed))
