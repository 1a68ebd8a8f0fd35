"""The service's wire protocol: every key expression and every message, with no I/O.

Keys live under one run namespace `dsarsa/<run-id>/`, grouped by who receives them, so
each role subscribes to its own folder plus `all/`:

    env/cmd, env/episode          master -> env     Command, EpisodeStart
    env/replay                    master -> env     EnvReplay (a rejoining env's commands)
    slaves/replay/<k>             master -> slave k Replay (a rejoining slave's Feedback)
    slaves/feedback               master -> slaves  Feedback          (Alg. 2 line 9)
    master/obs                    env -> master     Observation
    master/proposal/<k>           slave -> master   Proposal          (Alg. 2 line 7)
    master/answers/<lo>-<hi>      group -> master   Answers: the Proposals (or Acks) of a
                                                    group's slaves lo..hi for one Feedback
    master/ready/<role>           any -> master     Ready (the hello answering Start)
    master/report/<role>          any -> master     EnvReport, DropReport
    master/router                 router -> master  RouterNote (a session the router saw close)
    all/start, all/end, all/stop  master -> all     Start, End, Stop
    alive/env, alive/master, alive/slave/<k>        liveliness tokens
    env/wake, slaves/wake, master/wake              session-local: wakes a role's own loop

A message is a msgpack array [SCHEMA, run id, kind, run index, *fields]; the run index is
>= 0, or -1 (before the batch's first run) for a Stop and the DropReport answering it. An
Observation (6 fields) and a Feedback (7) carry their ack as one more field only when it
is not NO_ACK (`--ack`), so a run without acks sends the same bytes as one before them.
A RouterNote always carries run -1: the router knows the run's keys, not its runs.
`decode` never raises: it returns the message or a `Drop` naming the reason.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, final

import msgpack

from dsarsa.common.config import MAX_REWARD
from dsarsa.common.errors import ConfigError
from dsarsa.common.messages import NO_ACK, NO_ACTION, Command, Feedback, Observation, Proposal
from dsarsa.common.roles import MAX_K

SCHEMA = 1
MAX_MESSAGE = 1 << 20  # bytes; reports are split into parts far below this
REPORT_PART = 2000  # list entries per EnvReport part
RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
"""What a run id may be: the key namespace dsarsa/RUN_ID."""
_K = re.compile(r"\d{1,5}", re.ASCII)
_RANGE = re.compile(r"(\d{1,5})-(\d{1,5})", re.ASCII)


class Keys:
    """Every key expression of one run."""

    def __init__(self, run_id: str):
        if not RUN_ID.match(run_id):
            raise ConfigError(f"--run-id must match {RUN_ID.pattern}, got {run_id!r}")
        self.run_id = run_id
        root = self.root = f"dsarsa/{run_id}"
        self.cmd = f"{root}/env/cmd"
        self.episode = f"{root}/env/episode"
        self.env_replay = f"{root}/env/replay"
        self.to_env = f"{root}/env/**"
        self.feedback = f"{root}/slaves/feedback"
        self.to_slaves = f"{root}/slaves/**"
        self.obs = f"{root}/master/obs"
        self.router_note = f"{root}/master/router"
        self.answers_prefix = f"{root}/master/answers/"  # then LO-HI: answers()
        self.to_master = f"{root}/master/**"
        self.start = f"{root}/all/start"
        self.end = f"{root}/all/end"
        self.stop = f"{root}/all/stop"
        self.to_all = f"{root}/all/**"
        self.alive_env = f"{root}/alive/env"
        self.alive_master = f"{root}/alive/master"
        self.alive_any = f"{root}/alive/**"

    def wake(self, folder: str) -> str:
        """The session-local key that wakes the loop reading `folder`/** (no message)."""
        return f"{self.root}/{folder}/wake"

    def proposal(self, k: int) -> str:
        return f"{self.root}/master/proposal/{k}"

    def answers(self, lo: int, hi: int) -> str:
        """Where the group of slaves lo..hi (one process) sends its slaves' answers to a
        Feedback, as one Answers message."""
        return f"{self.answers_prefix}{lo}-{hi}"

    def answers_of(self, key: str) -> tuple[int, int] | None:
        """(lo, hi) of a group's answers key (lo < hi, written as answers() writes it), None
        for any other key."""
        key = str(key)
        m = _RANGE.fullmatch(key.removeprefix(self.answers_prefix))
        if m is None:
            return None
        lo, hi = int(m[1]), int(m[2])
        return (lo, hi) if lo < hi and key == self.answers(lo, hi) else None

    def replay(self, k: int) -> str:
        """Where the master sends a rejoining slave k the run's Feedback so far."""
        return f"{self.root}/slaves/replay/{k}"

    @property
    def replays(self) -> str:
        return f"{self.root}/slaves/replay/*"

    def ready(self, role: str) -> str:
        return f"{self.root}/master/ready/{role}"

    def report(self, role: str) -> str:
        return f"{self.root}/master/report/{role}"

    def alive_slave(self, k: int) -> str:
        return f"{self.root}/alive/slave/{k}"

    def who(self, alive_key: str) -> tuple[str, int] | None:
        """('env', 0), ('master', 0) or ('slave', k) for a liveliness key (as alive_env,
        alive_master or alive_slave write it); None otherwise."""
        key = str(alive_key)
        if key in (self.alive_env, self.alive_master):
            return key.rsplit("/", 1)[1], 0
        m = _K.fullmatch(key.removeprefix(f"{self.root}/alive/slave/"))
        if m is None or key != self.alive_slave(int(m[0])):
            return None
        return "slave", int(m[0])

    def data_keys(self, kmax: int) -> list[str]:
        """Every concrete data key of the run (for tests and tools)."""
        return [
            self.cmd,
            self.episode,
            self.feedback,
            self.obs,
            self.start,
            self.end,
            self.stop,
            self.report("env"),
            self.ready("env"),
        ] + [self.proposal(k) for k in range(kmax + 1)]


# -- control messages -----------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Start:
    """Hello from the master: run `run` of the batch starts with this seed and config, in a
    world of these sizes (n_states, n_actions, R_max or None), which a slave is told here
    so that it never builds a world."""

    seed: int
    config: dict
    spaces: tuple[int, int, float | None]


@dataclass(frozen=True, slots=True)
class Ready:
    """Hello back: `role` (env or slave k) has built its core for the run."""

    role: str
    k: int


@final
@dataclass(frozen=True, slots=True)
class EpisodeStart:
    """Episode boundary: the env resets and reports step 0 (Alg. 2 line 5)."""

    episode: int


@dataclass(frozen=True, slots=True)
class End:
    """The run is over: the env sends its EnvReport."""

    steps: int


@dataclass(frozen=True, slots=True)
class Stop:
    """The batch is over (or aborted): every role sends a DropReport and exits."""

    reason: str


@dataclass(frozen=True, slots=True)
class EnvReport:
    """Part `part` of `parts` of the env's measurements: per global step, the delay of the
    line (-1: prefill), the step whose command was applied and the step it was applied at."""

    part: int
    parts: int
    lags: list = field(default_factory=list)
    command_steps: list = field(default_factory=list)
    applied_steps: list = field(default_factory=list)
    drops: dict = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Ack:
    """Slave k has learned an episode's last Feedback, which asks for no proposal: the
    master waits for it (resending that Feedback), or a lost last Feedback would go
    unnoticed and the slave would miss the episode's terminal update."""

    episode: int
    step: int
    k: int


@dataclass(frozen=True, slots=True)
class Answers:
    """The answers of a group's slaves to one Feedback, in one message: each a Proposal
    or an Ack. The master takes each as if it came on its slave's own key, once it has
    checked that the group's key covers that slave (a repeated one is a repeat there)."""

    items: tuple = ()


@dataclass(frozen=True, slots=True)
class Replay:
    """Part of the run's Feedback stream for slave k, which (re)joined mid-run: entries
    `first`, first+1, ... of the stream, each [episode, step, action, reward, state, done,
    truncated] and, when it has one, its ack; `last` marks the part that ends with the
    Feedback now awaiting answers."""

    k: int
    first: int
    last: bool
    feedback: list = field(default_factory=list)


REPLAY_PART = 2000
"""Feedback entries per Replay message (about 60 kB)."""


@dataclass(frozen=True, slots=True)
class EnvReplay:
    """Part of the run's requests to the env, for an env service that (re)joined mid-run:
    entries `first`, first+1, ... each an EpisodeStart or a Command, in the order the
    master sent them. The env applies them without answering, and answers the last entry
    of the `last` part as if it were live."""

    first: int
    last: bool
    requests: list = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class RouterNote:
    """The router saw a session close (its certificate's name, zenoh id and address): the
    master records it among its events."""

    text: str


MAX_NOTE = 300
"""Characters of a RouterNote's text."""


@dataclass(frozen=True, slots=True)
class DropReport:
    """A role's drop counts per reason, sent on Stop."""

    role: str
    k: int
    drops: dict = field(default_factory=dict)


KINDS = (
    Observation,
    Feedback,
    Proposal,
    Command,
    Start,
    Ready,
    EpisodeStart,
    End,
    Stop,
    EnvReport,
    DropReport,
    Ack,
    Replay,
    EnvReplay,
    RouterNote,
    Answers,
)
_CODE = {cls: i for i, cls in enumerate(KINDS)}


@dataclass(slots=True)
class Message:
    """A decoded message of run `run` of the batch."""

    run: int
    body: object


@dataclass(frozen=True, slots=True)
class Limits:
    """What a valid step message may hold, known once the run's config is: its sizes, and
    whether an Observation or a Feedback may carry an ack (the run's --ack)."""

    n_states: int
    n_actions: int
    kmax: int
    acks: bool = True


DROP_REASONS = (
    "malformed",
    "schema",
    "run-id",
    "kind",
    "type",
    "range",
    "config",
    "stale",
    "refused",
    "late",
    "duplicate",
)


@dataclass(frozen=True, slots=True)
class Drop:
    """Why a message was dropped: one of DROP_REASONS, and a detail for the log."""

    reason: str
    detail: str = ""


class _Invalid(Exception):
    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason = reason


# -- encode -------------------------------------------------------------------------
def _feedback_fields(f: Feedback) -> list:
    """A Feedback's fields, its ack last only when it has one."""
    out = [f.episode, f.step, f.action, float(f.reward), f.state, f.done, f.truncated]
    if f.ack != NO_ACK:
        out.append(f.ack)
    return out


def _observation_fields(b: Observation) -> list:
    """An Observation's fields, its ack last only when it has one."""
    out = [b.episode, b.step, b.state, float(b.reward), b.done, b.truncated]
    if b.ack != NO_ACK:
        out.append(b.ack)
    return out


_STEP_FIELDS: dict[type, Callable[[Any], list]] = {
    Observation: _observation_fields,
    Feedback: _feedback_fields,
    Proposal: lambda b: [b.episode, b.step, b.k, b.action, float(b.confidence)],
    Command: lambda b: [b.episode, b.step, b.action],
}


_ANSWER_FIELDS: dict[type, Callable[[Any], list]] = {
    Proposal: _STEP_FIELDS[Proposal],
    Ack: lambda b: [b.episode, b.step, b.k],
}


def encode(run_id: str, run: int, body) -> bytes:
    code = _CODE[type(body)]
    step_fields = _STEP_FIELDS.get(type(body))
    if step_fields is not None:
        fields_ = step_fields(body)
    elif isinstance(body, Start):
        fields_ = [body.seed, body.config, list(body.spaces)]
    elif isinstance(body, Ready):
        fields_ = [body.role, body.k]
    elif isinstance(body, EpisodeStart):
        fields_ = [body.episode]
    elif isinstance(body, End):
        fields_ = [body.steps]
    elif isinstance(body, Stop):
        fields_ = [body.reason]
    elif isinstance(body, RouterNote):
        fields_ = [body.text]
    elif isinstance(body, Ack):
        fields_ = [body.episode, body.step, body.k]
    elif isinstance(body, Answers):
        fields_ = [[_CODE[type(a)], *_ANSWER_FIELDS[type(a)](a)] for a in body.items]
    elif isinstance(body, Replay):
        fields_ = [
            body.k,
            body.first,
            body.last,
            [_feedback_fields(f) for f in body.feedback],
        ]
    elif isinstance(body, EnvReplay):
        fields_ = [
            body.first,
            body.last,
            [[r.episode] if isinstance(r, EpisodeStart) else [r.episode, r.step, r.action] for r in body.requests],
        ]
    elif isinstance(body, EnvReport):
        fields_ = [
            body.part,
            body.parts,
            list(body.lags),
            list(body.command_steps),
            list(body.applied_steps),
            dict(body.drops),
        ]
    else:
        fields_ = [body.role, body.k, dict(body.drops)]
    return msgpack.packb([SCHEMA, run_id, code, run, *fields_], use_bin_type=True)


def report_parts(lags: list, command_steps: list, applied_steps: list, drops: dict) -> list[EnvReport]:
    """The env's measurements split into messages of REPORT_PART entries."""
    n = len(lags)
    parts = max(1, -(-n // REPORT_PART))
    return [
        EnvReport(
            i,
            parts,
            lags[i * REPORT_PART : (i + 1) * REPORT_PART],
            command_steps[i * REPORT_PART : (i + 1) * REPORT_PART],
            applied_steps[i * REPORT_PART : (i + 1) * REPORT_PART],
            drops if i == 0 else {},
        )
        for i in range(parts)
    ]


# -- decode -------------------------------------------------------------------------
def _int(v, name: str, lo: int | None = None, hi: int | None = None) -> int:
    if type(v) is not int:  # msgpack gives exact ints; bool is not one
        raise _Invalid("type", f"{name} must be an int, got {type(v).__name__}")
    if (lo is not None and v < lo) or (hi is not None and v >= hi):
        raise _Invalid("range", f"{name} must be in [{lo}, {hi}), got {v}")
    return v


def _float(v, name: str, lo: float | None = None, hi: float | None = None) -> float:
    if type(v) is not float and type(v) is not int:
        raise _Invalid("type", f"{name} must be a number, got {type(v).__name__}")
    v = float(v)
    if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
        raise _Invalid("range", f"{name} must be finite and in [{lo}, {hi}], got {v}")
    return v


def _bool(v, name: str) -> bool:
    if type(v) is not bool:
        raise _Invalid("type", f"{name} must be a bool, got {type(v).__name__}")
    return v


def _str(v, name: str, limit: int = 200) -> str:
    if not isinstance(v, str) or len(v) > limit:
        raise _Invalid("type", f"{name} must be a str of at most {limit} characters")
    return v


def _ints(v, name: str, lo: int) -> list:
    if not isinstance(v, list):
        raise _Invalid("type", f"{name} must be a list")
    return [_int(x, name, lo) for x in v]


def _reward(v) -> float:
    return _float(v, "reward", -MAX_REWARD, MAX_REWARD)


def _drops(v) -> dict:
    if not isinstance(v, dict) or len(v) > 64:
        raise _Invalid("type", "drops must be a map of at most 64 reasons")
    return {_str(r, "drop reason", 40): _int(n, "drop count", 0) for r, n in v.items()}


_SCALARS = (type(None), bool, int, float, str)


_OBS, _FB, _PROP, _CMD = (KINDS.index(c) for c in (Observation, Feedback, Proposal, Command))
_BEFORE_RUNS = frozenset(KINDS.index(c) for c in (Stop, DropReport, RouterNote))
"""The kinds that may carry run -1 (a role's run before its first): the Stop that ends a
batch, the DropReport that answers it, and a RouterNote (always -1)."""


def _step_body(code: int, f: list, lim: Limits):
    """The step messages' common case, accepted in one test of exact types and ranges;
    None sends anything else to _body, which names the reason (fast accept, slow explain)."""
    n = len(f)
    if code == _FB and (n == 7 or n == 8):
        if n == 7:
            ep, step, a, r, s, done, trunc = f
            ack = NO_ACK
        else:
            ep, step, a, r, s, done, trunc, ack = f
        if (
            type(ep) is int
            and type(step) is int
            and type(a) is int
            and type(r) is float
            and type(s) is int
            and type(done) is bool
            and type(trunc) is bool
            and ep >= 0
            and step >= 0
            and NO_ACTION <= a < lim.n_actions
            and (a == NO_ACTION) == (step == 0)
            and 0 <= s < lim.n_states
            and -MAX_REWARD <= r <= MAX_REWARD
            and (n == 7 or (lim.acks and type(ack) is int and 0 <= ack < step))  # applied at n-1: sent by then
        ):
            return Feedback(ep, step, a, r, s, done, trunc, ack)
    elif code == _PROP and n == 5:
        ep, step, k, a, c = f
        if (
            type(ep) is int
            and type(step) is int
            and type(k) is int
            and type(a) is int
            and type(c) is float
            and ep >= 0
            and step >= 0
            and 0 <= k <= lim.kmax
            and 0 <= a < lim.n_actions
            and 0.0 <= c <= 1.0
        ):
            return Proposal(ep, step, k, a, c)
    elif code == _OBS and (n == 6 or n == 7):
        if n == 6:
            ep, step, s, r, done, trunc = f
            ack = NO_ACK
        else:
            ep, step, s, r, done, trunc, ack = f
        if (
            type(ep) is int
            and type(step) is int
            and type(s) is int
            and type(r) is float
            and type(done) is bool
            and type(trunc) is bool
            and ep >= 0
            and step >= 0
            and 0 <= s < lim.n_states
            and -MAX_REWARD <= r <= MAX_REWARD
            and (n == 6 or (lim.acks and type(ack) is int and 0 <= ack < step))
        ):
            return Observation(ep, step, s, r, done, trunc, ack)
    elif code == _CMD and n == 3:
        ep, step, a = f
        if (
            type(ep) is int
            and type(step) is int
            and type(a) is int
            and ep >= 0
            and step >= 0
            and 0 <= a < lim.n_actions
        ):
            return Command(ep, step, a)
    return None


def _entries(v, sizes: tuple[int, ...]) -> list:
    """A replay's entries: a list of at most REPLAY_PART lists, each of one of `sizes`."""
    if not isinstance(v, list) or len(v) > REPLAY_PART:
        raise _Invalid("malformed", f"replay entries must be a list of at most {REPLAY_PART}")
    for e in v:
        if not isinstance(e, list) or len(e) not in sizes:
            raise _Invalid("malformed", f"a replay entry must be a list of {' or '.join(map(str, sizes))}")
    return v


MAX_ANSWERS = MAX_K + 1
"""Answers in one Answers message, at most: a group's slaves."""

ANSWER_BYTES, ENVELOPE_BYTES = 48, 96
"""The most bytes one answer of an Answers message takes (a Proposal: six fields, each int
at most 9 bytes), and its envelope (a 64-character run id)."""


def answers_bound(n: int) -> int:
    """The most bytes an Answers message of `n` answers takes."""
    return ENVELOPE_BYTES + ANSWER_BYTES * n


_ACK = KINDS.index(Ack)


def _list(v, name: str, most: int) -> list:
    if not isinstance(v, list) or len(v) > most:
        raise _Invalid("malformed", f"{name} must be a list of at most {most}")
    return v


def _answer(a, lim: Limits | None):
    """One answer of an Answers message: [kind, *fields] of a Proposal or an Ack."""
    if not isinstance(a, list) or not a or a[0] not in (_PROP, _ACK) or type(a[0]) is not int:
        raise _Invalid("kind", "an answer must be [kind, *fields] of a Proposal or an Ack")
    body = _step_body(_PROP, a[1:], lim) if lim is not None and a[0] == _PROP else None
    return body if body is not None else _body(a[0], a[1:], lim)


def _ack(f: list, n: int, step: int, lim: Limits | None) -> int:
    """The ack of a step message whose first `n` fields are the others: NO_ACK when it has
    none, else the step of the command applied at step-1, which was sent by then; none
    may come in a run without acks."""
    if len(f) <= n:
        return NO_ACK
    if lim is not None and not lim.acks:
        raise _Invalid("range", "an ack, in a run without --ack")
    return _int(f[n], "ack", 0, step)


def _body(code: int, f: list, lim: Limits | None):
    def arity(n: int, most: int | None = None) -> None:
        if not n <= len(f) <= (n if most is None else most):
            took = f"{n}" if most is None else f"{n} or {most}"
            raise _Invalid("malformed", f"{KINDS[code].__name__} takes {took} fields, got {len(f)}")

    ns = lim.n_states if lim else None
    na = lim.n_actions if lim else None
    cls = KINDS[code]
    if cls is Observation:
        arity(6, 7)
        step = _int(f[1], "step", 0)
        return Observation(
            _int(f[0], "episode", 0),
            step,
            _int(f[2], "state", 0, ns),
            _reward(f[3]),
            _bool(f[4], "done"),
            _bool(f[5], "truncated"),
            _ack(f, 6, step, lim),
        )
    if cls is Feedback:
        arity(7, 8)
        step = _int(f[1], "step", 0)
        action = _int(f[2], "action", NO_ACTION, na)
        if (action == NO_ACTION) != (step == 0):
            raise _Invalid("range", f"action {action} at step {step}: NO_ACTION only at step 0")
        return Feedback(
            _int(f[0], "episode", 0),
            step,
            action,
            _reward(f[3]),
            _int(f[4], "state", 0, ns),
            _bool(f[5], "done"),
            _bool(f[6], "truncated"),
            _ack(f, 7, step, lim),
        )
    if cls is Proposal:
        arity(5)
        return Proposal(
            _int(f[0], "episode", 0),
            _int(f[1], "step", 0),
            _int(f[2], "k", 0, lim.kmax + 1 if lim else None),
            _int(f[3], "action", 0, na),
            _float(f[4], "confidence", 0.0, 1.0),
        )
    if cls is Command:
        arity(3)
        return Command(_int(f[0], "episode", 0), _int(f[1], "step", 0), _int(f[2], "action", 0, na))
    if cls is Start:
        arity(3)
        cfg, sp = f[1], f[2]
        if not isinstance(cfg, dict) or not all(isinstance(k, str) and isinstance(v, _SCALARS) for k, v in cfg.items()):
            raise _Invalid("type", "config must be a map of names to scalars")
        if not isinstance(sp, list) or len(sp) != 3:
            raise _Invalid("type", "spaces must be [n_states, n_actions, r_max]")
        r_max = None if sp[2] is None else _float(sp[2], "r_max", -MAX_REWARD, MAX_REWARD)
        return Start(_int(f[0], "seed", 0), cfg, (_int(sp[0], "n_states", 1), _int(sp[1], "n_actions", 1), r_max))
    if cls is Ready:
        arity(2)
        role = _str(f[0], "role", 20)
        if role not in ("env", "slave"):
            raise _Invalid("range", f"role must be env or slave, got {role!r}")
        return Ready(role, _int(f[1], "k", 0))
    if cls is EpisodeStart:
        arity(1)
        return EpisodeStart(_int(f[0], "episode", 0))
    if cls is End:
        arity(1)
        return End(_int(f[0], "steps", 0))
    if cls is Stop:
        arity(1)
        return Stop(_str(f[0], "reason"))
    if cls is RouterNote:
        arity(1)
        return RouterNote(_str(f[0], "note", MAX_NOTE))
    if cls is EnvReport:
        arity(6)
        parts = _int(f[1], "parts", 1)
        return EnvReport(
            _int(f[0], "part", 0, parts),
            parts,
            _ints(f[2], "lags", -1),
            _ints(f[3], "command_steps", -1),
            _ints(f[4], "applied_steps", 0),
            _drops(f[5]),
        )
    if cls is Replay:
        arity(4)
        fbs = []
        for e in _entries(f[3], (7, 8)):
            fb = _step_body(_FB, e, lim) if lim else None
            fbs.append(fb if fb is not None else _body(_FB, e, lim))
        return Replay(
            _int(f[0], "k", 0, lim.kmax + 1 if lim else None), _int(f[1], "first", 0), _bool(f[2], "last"), fbs
        )
    if cls is EnvReplay:
        arity(3)
        reqs = [
            EpisodeStart(_int(e[0], "episode", 0)) if len(e) == 1 else _body(_CMD, e, lim)
            for e in _entries(f[2], (1, 3))
        ]
        return EnvReplay(_int(f[0], "first", 0), _bool(f[1], "last"), reqs)
    if cls is Answers:
        most = lim.kmax + 1 if lim is not None else MAX_ANSWERS  # one a slave of the run
        return Answers(tuple(_answer(a, lim) for a in _list(f, "answers", most)))
    arity(3)
    if cls is Ack:
        return Ack(_int(f[0], "episode", 0), _int(f[1], "step", 0), _int(f[2], "k", 0, lim.kmax + 1 if lim else None))
    return DropReport(_str(f[0], "role", 20), _int(f[1], "k", 0), _drops(f[2]))


def decode(data: bytes, run_id: str, limits: Limits | None = None) -> Message | Drop:
    """The message in `data`, or the reason it must be dropped.

    Without `limits` (before a run's config is known) states, actions and k are checked
    only for type and sign.
    """
    if len(data) > MAX_MESSAGE:
        return Drop("malformed", f"{len(data)} bytes > {MAX_MESSAGE}")
    try:
        obj = msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True)
    except msgpack.ExtraData:
        return Drop("malformed", "trailing bytes after the message")
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        return Drop("malformed", f"not msgpack: {type(exc).__name__}")
    if type(obj) is not list or len(obj) < 4:
        return Drop("malformed", "not an envelope [schema, run id, kind, run, ...]")
    schema, rid, code, run = obj[0], obj[1], obj[2], obj[3]
    if schema != SCHEMA or type(schema) is bool:
        return Drop("schema", f"schema {schema!r}, expected {SCHEMA}")
    if rid != run_id:
        return Drop("run-id", f"run id {str(rid)[:70]!r}, expected {run_id!r}")
    if type(code) is not int or not 0 <= code < len(KINDS):
        return Drop("kind", f"unknown kind {code!r}")
    f = obj[4:]
    if limits is not None and type(run) is int and run >= 0:
        body = _step_body(code, f, limits)
        if body is not None:
            return Message(run, body)
    try:
        run = _int(run, "run", -1 if code in _BEFORE_RUNS else 0)
        return Message(run, _body(code, f, limits))
    except _Invalid as exc:
        return Drop(exc.reason, str(exc))
