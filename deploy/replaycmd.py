"""`dsarsa replay RUNDIR`: re-derive a run's results from its journal alone, in one
process, and say whether they equal the results file.

Each run is rebuilt from the journal's config and the run's seed, by the composition root
as every driver builds it: the master's core and loop are fed the journaled observations
and proposals, and every Feedback and command they make must equal the journaled one; the
learners are fed the journaled Feedback stream, and every journaled proposal must equal
what its slave's learner proposes. The re-derived runs are then compared with the results
file, field by field: seed, episode_returns, episode_lengths, step_rewards,
predicted_delay, and which slaves took part in each step.

Exit status: 0 equal, 1 different (the first difference is printed), 2 bad input.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

from dsarsa.common.compose import (RunOutput, build_learner, build_loop, build_master, build_world,
                                   results, write_json)
from dsarsa.common.config import RunConfig
from dsarsa.common.errors import ConfigError, require
from dsarsa.common.journal import (FILE_NAME, Close, EpisodeBegin, Header, RunBegin, RunEnd, Scan,
                                   Step, read)
from dsarsa.common.messages import Command, Observation
from dsarsa.common.seeding import run_seed
from dsarsa.common.wire import EpisodeStart
from dsarsa.deploy.runargs import check_out_path
from dsarsa.master.loop import Finished

STANDARD = ("seed", "episode_returns", "episode_lengths", "step_rewards", "predicted_delay")
"""The results' standard fields of a run, as `dsarsa run` writes them."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("rundir", metavar="RUNDIR",
                   help=f"the run folder of `dsarsa up` (holding {FILE_NAME}), or a journal file")
    p.add_argument("--out", help="write the re-derived results to FILE.json (the `dsarsa run` schema)")
    p.add_argument("--results", metavar="FILE.json",
                   help="the results file to compare with (default: the one the journal names, "
                        "else RUNDIR without .run, plus .json)")


def track(participants: list, step: int, ks: list[int]) -> None:
    """The results' `participants`: [first step, steps, ks] for each stretch of equal ks."""
    if participants and participants[-1][2] == ks:
        participants[-1][1] += 1
    else:
        participants.append([step, 1, ks])


@dataclass
class Replay:
    """The journal's runs, re-derived."""

    path: Path
    header: Header | None = None
    cfg: RunConfig | None = None
    outputs: list[RunOutput] = field(default_factory=list)
    participants: list[list] = field(default_factory=list)      # per finished run
    partial: dict | None = None                                 # the unfinished run, if any
    steps: int = 0
    checked: int = 0                                            # proposals checked
    mismatch: str | None = None                                 # the first one
    close: Close | None = None
    scan: Scan | None = None

    def differ(self, where: str, text: str) -> None:
        if self.mismatch is None:
            self.mismatch = f"{where}: {text}"


class Replayer:
    """Folds a journal's records into its runs (one MasterLoop and one learner per run)."""

    def __init__(self, path: Path):
        self.out = Replay(path)
        self.run = -1
        self.loop = self.core = self.learner = None
        self.request = None
        self.parts: list = []

    def bad(self, text: str):
        raise ConfigError(f"journal {self.out.path}: {text}")

    def on_header(self, h: Header) -> None:
        if self.out.header is not None:
            self.bad("a second header")
        self.out.header = h
        try:
            cfg = RunConfig.from_dict(h.config).resolve()
            self.world = build_world(cfg)
        except ConfigError as exc:
            self.bad(f"its config is refused: {exc}")
        require(cfg.seed == h.seed, f"journal {self.out.path}: its root seed {h.seed} is not its "
                f"config's {cfg.seed}")
        self.out.cfg = self.cfg = cfg

    def on_run(self, r: RunBegin) -> None:
        if self.loop is not None:
            self.bad(f"run {r.run} starts before run {self.run} ends")
        if r.run != len(self.out.outputs):
            self.bad(f"run {r.run} starts after {len(self.out.outputs)} finished run(s)")
        seed = run_seed(self.cfg.seed, r.run)
        if r.seed != seed:
            self.out.differ(f"run {r.run}", f"seed {r.seed} in the journal, {seed} from the config")
        self.run = r.run
        self.core = build_master(self.cfg, r.seed)
        self.loop = build_loop(self.cfg, self.core)
        self.learner = build_learner(self.cfg, self.world, r.seed)
        self.parts = []
        self.request = self.loop.start()

    def on_episode(self, e: EpisodeBegin) -> None:
        if self.loop is None:
            self.bad(f"episode {e.episode} outside a run")
        if not isinstance(self.request, EpisodeStart) or self.request.episode != e.episode:
            self.bad(f"run {self.run}: episode {e.episode} starts where the loop asks for {self.request}")

    def on_step(self, st: Step) -> None:
        fb, req, out = st.feedback, self.request, self.out
        where = f"run {self.run} episode {fb.episode} step {fb.step}"
        if self.loop is None:
            self.bad(f"{where}: a step outside a run")
        if isinstance(req, EpisodeStart):
            expect = (req.episode, 0)
        elif isinstance(req, Command):
            expect = (req.episode, req.step + 1)
        else:
            self.bad(f"{where}: a step after the run's budget is spent")
        if (fb.episode, fb.step) != expect:
            self.bad(f"{where}: out of order, the loop expects episode {expect[0]} step {expect[1]}")
        made = self.loop.on_observation(Observation(fb.episode, fb.step, fb.state, fb.reward,
                                                    fb.done, fb.truncated))
        if made != fb:
            out.differ(where, f"the journal's Feedback {fb} is not the master's {made}")
        mine = {p.k: p for p in self.learner.observe(fb)}       # the learners learn what the slaves got
        if fb.last:
            if st.proposals or st.command is not None:
                self.bad(f"{where}: an episode's last Feedback with proposals or a command")
            self.request = self.loop.on_proposals(())
            return
        ks = st.participants
        if st.command is None or not ks:
            self.bad(f"{where}: a step with no {'command' if ks else 'proposals'}")
        if ks != sorted(set(ks)) or not set(ks) <= mine.keys():
            self.bad(f"{where}: proposals of slaves {ks}, and the run's slaves are {sorted(mine)}")
        for p in st.proposals:
            q = mine[p.k]
            if (p.action, p.confidence) != (q.action, q.confidence):
                out.differ(where, f"slave {p.k} proposed action {p.action} with confidence "
                                  f"{p.confidence!r} in the journal; its learner proposes action "
                                  f"{q.action} with confidence {q.confidence!r}")
        out.checked += len(ks)
        self.request = cmd = self.loop.on_proposals(st.proposals)
        if (cmd.action, self.core.chosen.k) != (st.command.action, st.chosen):
            out.differ(where, f"the journal's command is action {st.command.action} of slave "
                              f"{st.chosen}; the master chooses action {cmd.action} of slave "
                              f"{self.core.chosen.k}")
        track(self.parts, self.core.steps - 1, ks)
        out.steps += 1

    def on_end(self, e: RunEnd) -> None:
        if self.loop is None or e.run != self.run:
            self.bad(f"the end of run {e.run} outside it")
        if not isinstance(self.request, Finished):
            self.bad(f"run {e.run} ends before its budget is spent (the loop asks for {self.request})")
        if (e.steps, e.episodes) != (self.core.steps, len(self.core.record.episode_lengths)):
            self.out.differ(f"run {e.run}", f"ends after {e.steps} steps and {e.episodes} episodes "
                            f"in the journal; the replay has {self.core.steps} and "
                            f"{len(self.core.record.episode_lengths)}")
        self.out.outputs.append(RunOutput(self.core.record, []))
        self.out.participants.append(self.parts)
        self.loop = None

    def finish(self) -> Replay:
        if self.loop is not None and self.core.steps > 0:
            self.out.partial = {**RunOutput(self.core.record, []).as_json(self.cfg),
                                "participants": self.parts}
        return self.out

    def feed(self, records) -> Replay:
        handlers = {Header: self.on_header, RunBegin: self.on_run, EpisodeBegin: self.on_episode,
                    Step: self.on_step, RunEnd: self.on_end}
        for rec in records:
            if self.out.close is not None:
                self.bad("records after its close record")
            if isinstance(rec, Close):
                self.out.close = rec
            else:
                handlers[type(rec)](rec)
        return self.finish()


def replay(path: Path) -> Replay:
    """Every run of the journal at `path`, re-derived (ConfigError: a bad journal)."""
    scan = Scan(path)
    out = Replayer(path).feed(read(path, scan))
    out.scan = scan
    return out


def journal_path(rundir: str) -> Path:
    p = Path(rundir)
    if p.is_dir():
        j = p / FILE_NAME
        require(j.is_file(), f"RUNDIR {rundir!r} holds no {FILE_NAME} (a run of `dsarsa up "
                             "--no-journal`, or not a run folder)")
        return j
    require(p.is_file(), f"RUNDIR {rundir!r} does not exist")
    return p


def results_path(given: str | None, header: Header, journal: Path) -> Path:
    if given is not None:
        require(Path(given).is_file(), f"--results {given!r} does not exist")
        return Path(given)
    candidates = [Path(header.results)] if header.results else []
    rundir = journal.parent
    if rundir.suffix == ".run" and all(c.resolve() != rundir.with_suffix(".json").resolve() for c in candidates):
        candidates.append(rundir.with_suffix(".json"))      # the run folder was moved with it
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(f"no results file to compare with ({', '.join(map(str, candidates)) or 'none named'}"
                      f" not found); --results FILE.json names one")


def first_difference(name: str, a, b) -> str | None:
    """The first place where the results file's value a and the journal's b differ."""
    if a == b:
        return None
    if isinstance(a, list) and isinstance(b, list):
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return f"{name}[{i}]: results file {x!r}, journal {y!r}"
        return f"{name}: {len(a)} entries in the results file, {len(b)} in the journal"
    return f"{name}: results file {a!r}, journal {b!r}"


def compare(rep: Replay, data: dict) -> str | None:
    """The first difference between the results file `data` and the replay, or None."""
    require(isinstance(data.get("config"), dict), "the results file has no config")
    for key in sorted(set(data.get("config", {})) | set(rep.header.config)):
        diff = first_difference(f"config {key}", data["config"].get(key), rep.header.config.get(key))
        if diff:
            return diff
    runs = data.get("runs")
    require(isinstance(runs, list) and all(isinstance(r, dict) for r in runs),
            "the results file has no list of runs")
    if len(runs) != len(rep.outputs):
        return f"{len(runs)} finished run(s) in the results file, {len(rep.outputs)} in the journal"
    for i, (got, out, parts) in enumerate(zip(runs, rep.outputs, rep.participants)):
        mine = {**out.as_json(rep.cfg), "participants": parts}
        for name in (*STANDARD, "participants"):
            if name == "participants" and name not in got:
                continue                              # a `dsarsa run` file has no participants
            diff = first_difference(f"run {i} {name}", got.get(name), mine.get(name))
            if diff:
                return diff
    if "partial_run" in data and rep.partial is not None:
        return compare_partial(data["partial_run"], rep.partial)
    return None


def compare_partial(got: dict, mine: dict) -> str | None:
    """An unfinished run: the journal holds its decided steps, and the master may have
    taken one more observation (its rewards and returns) before it stopped."""
    for name in (*STANDARD, "participants"):
        a, b = got.get(name), mine.get(name)
        if name in ("seed", "predicted_delay", "participants") or not isinstance(a, list) \
                or not isinstance(b, list) or len(a) not in (len(b), len(b) + 1):
            diff = first_difference(f"partial run {name}", a, b)
        else:
            diff = first_difference(f"partial run {name}", a[:len(b)], b)
        if diff:
            return diff
    return None


def main(args: argparse.Namespace) -> int:
    out = check_out_path(args.out) if args.out else None
    path = journal_path(args.rundir)
    rep = replay(path)
    cfg, head = rep.cfg, rep.header
    print(f"dsarsa replay: {path}: run {head.run_id}, {len(rep.outputs)} of {cfg.runs} run(s) "
          f"finished, {rep.steps:,} steps re-derived", flush=True)
    if rep.scan.torn:
        print(f"  note: {rep.scan.describe()}; ignored")
    if rep.close is None:
        print("  note: no close record: its master did not stop in order (killed, or still running)")
    elif rep.close.error:
        print(f"  note: its master stopped with: {rep.close.error}")
    if rep.partial is not None:
        print(f"  note: run {len(rep.outputs)} did not finish: {len(rep.partial['predicted_delay']):,} "
              "decided steps of it are journaled")
    if out is not None:
        data = results(cfg, rep.outputs + [None] * (cfg.runs - len(rep.outputs)))
        if rep.partial is not None:
            data["partial_run"] = rep.partial
        write_json(out, data)
        print(f"  wrote {out}")
    if rep.mismatch is None:
        print(f"  proposals: all {rep.checked:,} equal their slaves' learners; every Feedback and "
              "command equals the master's")
    else:
        print(f"  MISMATCH: {rep.mismatch}")
    rpath = results_path(args.results, head, path)
    try:
        data = json.loads(rpath.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"results file {str(rpath)!r}: cannot read ({type(exc).__name__}: {exc})") from None
    require(isinstance(data, dict), f"results file {str(rpath)!r} is not a results file")
    own = data.get("distributed", {}).get("run_id") if isinstance(data.get("distributed"), dict) else None
    require(own in (None, head.run_id), f"results file {str(rpath)!r} is of run {own}, and the "
            f"journal of run {head.run_id}")
    diff = compare(rep, data)
    if diff is None:
        names = [*STANDARD, *(["participants"] if all("participants" in r for r in data["runs"]) else [])]
        print(f"  results: equal to {rpath} ({', '.join(names)})")
    else:
        print(f"  results DIFFER from {rpath}: first difference: {diff}")
    return 0 if diff is None and rep.mismatch is None else 1
