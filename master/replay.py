"""A journal folded back into its runs, in one process, with no I/O but the journal's read:
the master's core and loop are fed the journaled observations and proposals, and every
Feedback and command they make must equal the journaled one; given a learner factory, the
learners are fed the journaled Feedback stream and every journaled proposal must equal
what its slave's learner proposes. `dsarsa replay` checks a run with it, and a restarted
master rebuilds itself with it (its loop, core and participants, and, given an env
replay, each finished run's env measurements re-derived from the env's requests).

The learners and the env are the other roles' code: the caller (deploy/) passes in the
functions that build them, so the master role never imports another role.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

from dsarsa.common.config import RunConfig
from dsarsa.common.errors import ConfigError, require
from dsarsa.common.journal import Close, EpisodeBegin, Header, RunBegin, RunEnd, Scan, Step, read
from dsarsa.common.messages import Command, Feedback, Observation, Proposal
from dsarsa.common.protocols import Learner
from dsarsa.common.seeding import run_seed
from dsarsa.common.wire import EpisodeStart
from dsarsa.master.build import build_loop, build_master
from dsarsa.master.core import MasterCore
from dsarsa.master.loop import Finished, MasterLoop
from dsarsa.master.outputs import RunOutput, partial_run, track

LearnerFactory = Callable[[RunConfig, int], Learner]
"""(config, run seed) -> every slave of the run, in one learner object."""
DeriveEnv = Callable[[RunConfig, int, Sequence["EpisodeStart | Command"]], tuple[list, list, list]]
"""(config, run seed, the run's requests to the env) -> its lags, command and applied steps."""

STANDARD = ("seed", "episode_returns", "episode_lengths", "step_rewards", "predicted_delay")
"""The results' standard fields of a run, as `dsarsa run` writes them."""


@dataclass
class Replay:
    """The journal's runs, re-derived."""

    path: Path
    header: Header | None = None
    cfg: RunConfig | None = None
    outputs: list[RunOutput] = field(default_factory=list)
    participants: list[list] = field(default_factory=list)  # per finished run
    env: list[tuple[list, list, list]] = field(default_factory=list)
    """Per finished run, with `derive_env`: the env's lags, command steps and applied steps."""
    partial: dict | None = None  # the unfinished run, if any
    steps: int = 0
    checked: int = 0  # proposals checked
    mismatch: str | None = None  # the first one
    close: Close | None = None
    scan: Scan | None = None

    def differ(self, where: str, text: str) -> None:
        if self.mismatch is None:
            self.mismatch = f"{where}: {text}"


class Replayer:
    """Folds a journal's records into its runs (one MasterLoop per run; with a learner
    factory, one learner of every slave too; with an env replay, each finished run's env
    replayed)."""

    def __init__(self, path: Path, learners: LearnerFactory | None = None, env_replay: DeriveEnv | None = None):
        self.out = Replay(path)
        self.learners, self.env_replay = learners, env_replay
        self.run = -1
        self.cfg: RunConfig | None = None
        self.seed = 0
        self.loop: MasterLoop | None = None
        self.core: MasterCore | None = None
        self.learner: Learner | None = None
        self.request: EpisodeStart | Command | Finished | None = None
        self.parts: list = []
        self.requests: list = []  # the current run's requests to the env, in order

    def bad(self, text: str) -> NoReturn:
        raise ConfigError(f"journal {self.out.path}: {text}")

    def on_header(self, h: Header) -> None:
        if self.out.header is not None:
            self.bad("a second header")
        self.out.header = h
        try:
            cfg = RunConfig.from_dict(h.config).resolve()
        except ConfigError as exc:
            self.bad(f"its config is refused: {exc}")
        require(cfg.seed == h.seed, f"journal {self.out.path}: its root seed {h.seed} is not its config's {cfg.seed}")
        self.out.cfg = self.cfg = cfg

    def on_run(self, r: RunBegin) -> None:
        if self.loop is not None:
            self.bad(f"run {r.run} starts before run {self.run} ends")
        if r.run != len(self.out.outputs):
            self.bad(f"run {r.run} starts after {len(self.out.outputs)} finished run(s)")
        assert self.cfg is not None, "read() yields the header first"
        seed = run_seed(self.cfg.seed, r.run)
        if r.seed != seed:
            self.out.differ(f"run {r.run}", f"seed {r.seed} in the journal, {seed} from the config")
        self.run = r.run
        self.core = build_master(self.cfg, r.seed)
        self.loop = build_loop(self.cfg, self.core)
        try:
            self.learner = self.learners(self.cfg, r.seed) if self.learners is not None else None
        except ConfigError as exc:
            self.bad(f"its config is refused: {exc}")
        self.parts, self.requests = [], []
        self.seed = r.seed
        self.request = self.loop.start()

    def on_episode(self, e: EpisodeBegin) -> None:
        if self.loop is None:
            self.bad(f"episode {e.episode} outside a run")
        if not isinstance(self.request, EpisodeStart) or self.request.episode != e.episode:
            self.bad(f"run {self.run}: episode {e.episode} starts where the loop asks for {self.request}")
        add_request(self.requests, self.request)

    def on_step(self, st: Step) -> None:
        fb, req, out = st.feedback, self.request, self.out
        where = f"run {self.run} episode {fb.episode} step {fb.step}"
        if self.loop is None:
            self.bad(f"{where}: a step outside a run")
        assert self.cfg is not None and self.core is not None, "on_run built the loop and its core"
        if isinstance(req, EpisodeStart):
            expect = (req.episode, 0)
        elif isinstance(req, Command):
            expect = (req.episode, req.step + 1)
        else:
            self.bad(f"{where}: a step after the run's budget is spent")
        if (fb.episode, fb.step) != expect:
            self.bad(f"{where}: out of order, the loop expects episode {expect[0]} step {expect[1]}")
        made = self.loop.on_observation(
            Observation(fb.episode, fb.step, fb.state, fb.reward, fb.done, fb.truncated, fb.ack)
        )
        if made != fb:
            out.differ(where, f"the journal's Feedback {fb} is not the master's {made}")
        # The learners learn what the slaves got.
        mine: dict[int, Proposal] = {p.k: p for p in self.learner.observe(fb)} if self.learner is not None else {}
        if fb.last:
            if st.proposals or st.command is not None:
                self.bad(f"{where}: an episode's last Feedback with proposals or a command")
            self.request = self.loop.on_proposals(())
            return
        ks = st.participants
        if st.command is None or not ks:
            self.bad(f"{where}: a step with no {'command' if ks else 'proposals'}")
        if ks != sorted(set(ks)) or not set(ks) <= set(self.cfg.slave_ks):
            self.bad(f"{where}: proposals of slaves {ks}, and the run's slaves are {self.cfg.slave_ks}")
        checked = self.learner is not None
        for p in st.proposals if checked else ():
            q = mine[p.k]
            if (p.action, p.confidence) != (q.action, q.confidence):
                out.differ(
                    where,
                    f"slave {p.k} proposed action {p.action} with confidence "
                    f"{p.confidence!r} in the journal; its learner proposes action "
                    f"{q.action} with confidence {q.confidence!r}",
                )
        out.checked += len(ks) if checked else 0
        self.request = cmd = self.loop.on_proposals(st.proposals)
        assert isinstance(cmd, Command) and self.core.chosen is not None, "a decided step has a command"
        add_request(self.requests, cmd)
        if (cmd.action, self.core.chosen.k) != (st.command.action, st.chosen):
            out.differ(
                where,
                f"the journal's command is action {st.command.action} of slave "
                f"{st.chosen}; the master chooses action {cmd.action} of slave "
                f"{self.core.chosen.k}",
            )
        track(self.parts, self.core.steps - 1, ks)
        out.steps += 1

    def on_end(self, e: RunEnd) -> None:
        if self.loop is None or e.run != self.run:
            self.bad(f"the end of run {e.run} outside it")
        if not isinstance(self.request, Finished):
            self.bad(f"run {e.run} ends before its budget is spent (the loop asks for {self.request})")
        assert self.cfg is not None and self.core is not None, "on_run built the loop and its core"
        if (e.steps, e.episodes) != (self.core.steps, len(self.core.record.episode_lengths)):
            self.out.differ(
                f"run {e.run}",
                f"ends after {e.steps} steps and {e.episodes} episodes "
                f"in the journal; the replay has {self.core.steps} and "
                f"{len(self.core.record.episode_lengths)}",
            )
        lags: list = []
        if self.env_replay is not None:  # the env's measurements: its requests, replayed
            lags, cs, ap = self.env_replay(self.cfg, self.seed, self.requests)
            self.out.env.append((lags, cs, ap))
        self.out.outputs.append(RunOutput(self.core.record, lags))
        self.out.participants.append(self.parts)
        self.loop = None
        self.requests = []

    def finish(self) -> Replay:
        if self.loop is not None and self.core is not None and self.core.steps > 0:
            assert self.cfg is not None, "read() yields the header first"
            self.out.partial = partial_run(self.cfg, self.core, self.parts)
        return self.out

    def feed(self, records) -> Replay:
        handlers: dict[type, Callable[[Any], None]] = {
            Header: self.on_header,
            RunBegin: self.on_run,
            EpisodeBegin: self.on_episode,
            Step: self.on_step,
            RunEnd: self.on_end,
        }
        for rec in records:
            if isinstance(rec, Close):
                self.out.close = rec
            else:
                self.out.close = None  # records after a close: the run was resumed
                handlers[type(rec)](rec)
        return self.finish()


def replay(path: Path, learners: LearnerFactory | None = None, env_replay: DeriveEnv | None = None) -> Replay:
    """Every run of the journal at `path`, re-derived (ConfigError: a bad journal), the
    proposals checked against `learners`' when it is given."""
    scan = Scan(path)
    out = Replayer(path, learners, env_replay).feed(read(path, scan))
    out.scan = scan
    return out


def add_request(requests: list, request) -> None:
    """The env's next request, in order; an episode start journaled twice in a row (by a
    master that died before that episode's first step, then resumed) is one request."""
    if not (type(request) is EpisodeStart and requests and requests[-1] == request):
        requests.append(request)


def run_streams(path: Path, run: int) -> tuple[list, list]:
    """Run `run`'s journaled Feedback stream (what its slaves learned) and its requests to
    the env (EpisodeStart and Command, in the order sent), for a role that rejoins."""
    feedback: list[Feedback] = []
    requests: list[EpisodeStart | Command] = []
    current: int | None = None
    for rec in read(path):
        if isinstance(rec, RunBegin):
            if current == run:
                break
            current = rec.run
        elif current != run:
            continue
        elif isinstance(rec, Step):
            feedback.append(rec.feedback)
            if rec.command is not None:
                add_request(requests, rec.command)
        elif isinstance(rec, EpisodeBegin):
            add_request(requests, EpisodeStart(rec.episode))
    return feedback, requests
