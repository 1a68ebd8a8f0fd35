"""`dsarsa replay RUNDIR`: re-derive a run's results from its journal alone, in one
process, and say whether they equal the results file.

Each run is rebuilt from the journal's config and the run's seed, by the composition root
as every driver builds it: the master's core and loop are fed the journaled observations
and proposals, and every Feedback and command they make must equal the journaled one; the
learners are fed the journaled Feedback stream, and every journaled proposal must equal
what its slave's learner proposes. The re-derived runs are then compared with the results
file, field by field: seed, episode_returns, episode_lengths, step_rewards,
predicted_delay, and which slaves took part in each step.

Exit status: 0 equal, 1 different (the first difference is printed), 2 bad input. Code
other than this process's (the provenance in the journal's header and in the results file)
is a warning on stderr, one line per file naming each difference; it leaves the status as
it is.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dsarsa.common.errors import ConfigError, require
from dsarsa.common.journal import FILE_NAME, Header
from dsarsa.common.provenance import differences
from dsarsa.deploy.compose import replay_learner
from dsarsa.deploy.runargs import check_out_path
from dsarsa.master.replay import STANDARD, Replay, replay
from dsarsa.master.results import results, write_json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "rundir", metavar="RUNDIR", help=f"the run folder of `dsarsa up` (holding {FILE_NAME}), or a journal file"
    )
    p.add_argument("--out", help="write the re-derived results to FILE.json (the `dsarsa run` schema)")
    p.add_argument(
        "--results",
        metavar="FILE.json",
        help="the results file to compare with (default: the one the journal names, "
        "else RUNDIR without .run, plus .json)",
    )


def journal_path(rundir: str) -> Path:
    p = Path(rundir)
    if p.is_dir():
        j = p / FILE_NAME
        require(
            j.is_file(),
            f"RUNDIR {rundir!r} holds no {FILE_NAME} (a run of `dsarsa up --no-journal`, or not a run folder)",
        )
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
        candidates.append(rundir.with_suffix(".json"))  # the run folder was moved with it
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(
        f"no results file to compare with ({', '.join(map(str, candidates)) or 'none named'}"
        f" not found); --results FILE.json names one"
    )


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
    assert rep.header is not None and rep.cfg is not None, "replay() reads the journal's header first"
    for key in sorted(set(data.get("config", {})) | set(rep.header.config)):
        diff = first_difference(f"config {key}", data["config"].get(key), rep.header.config.get(key))
        if diff:
            return diff
    runs = data.get("runs")
    if not (isinstance(runs, list) and all(isinstance(r, dict) for r in runs)):
        raise ConfigError("the results file has no list of runs")
    if len(runs) != len(rep.outputs):
        return f"{len(runs)} finished run(s) in the results file, {len(rep.outputs)} in the journal"
    for i, (got, out, parts) in enumerate(zip(runs, rep.outputs, rep.participants)):
        mine = {**out.as_json(rep.cfg), "participants": parts}
        for name in (*STANDARD, "participants"):
            if name == "participants" and name not in got:
                continue  # a `dsarsa run` file has no participants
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
        if (
            name in ("seed", "participants")
            or not isinstance(a, list)
            or not isinstance(b, list)
            or len(a) not in (len(b), len(b) + 1)
        ):
            diff = first_difference(f"partial run {name}", a, b)
        else:
            diff = first_difference(f"partial run {name}", a[: len(b)], b)
        if diff:
            return diff
    return None


def warn_code(what: str, path: Path, recorded: object) -> None:
    """One `warning:` line on stderr if the code `recorded` for a file is not this one."""
    diffs = differences(recorded)
    if diffs:
        detail = "; ".join(diffs) if isinstance(recorded, dict) else diffs[0]
        print(f"warning: {what} {path}: other code than this replay's ({detail})", file=sys.stderr, flush=True)


def main(args: argparse.Namespace) -> int:
    out = check_out_path(args.out) if args.out else None
    path = journal_path(args.rundir)
    rep = replay(path, learners=replay_learner)
    cfg, head = rep.cfg, rep.header
    assert cfg is not None and head is not None and rep.scan is not None, "replay() reads the header, keeps the scan"
    print(
        f"dsarsa replay: {path}: run {head.run_id}, {len(rep.outputs)} of {cfg.runs} run(s) "
        f"finished, {rep.steps:,} steps re-derived",
        flush=True,
    )
    warn_code("journal", path, head.provenance)
    if rep.scan.torn:
        print(f"  note: {rep.scan.describe()}; ignored")
    if rep.close is None:
        print("  note: no close record: its master did not stop in order (killed, or still running)")
    elif rep.close.error:
        print(f"  note: its master stopped with: {rep.close.error}")
    if rep.partial is not None:
        print(
            f"  note: run {len(rep.outputs)} did not finish: {len(rep.partial['predicted_delay']):,} "
            "decided steps of it are journaled"
        )
    if out is not None:
        data = results(cfg, [*rep.outputs, *[None] * (cfg.runs - len(rep.outputs))])
        if rep.partial is not None:
            data["partial_run"] = rep.partial
        write_json(out, data)
        print(f"  wrote {out}")
    if rep.mismatch is None:
        print(
            f"  proposals: all {rep.checked:,} equal their slaves' learners; every Feedback and "
            "command equals the master's"
        )
    else:
        print(f"  MISMATCH: {rep.mismatch}")
    rpath = results_path(args.results, head, path)
    try:
        data = json.loads(rpath.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"results file {str(rpath)!r}: cannot read ({type(exc).__name__}: {exc})") from None
    require(isinstance(data, dict), f"results file {str(rpath)!r} is not a results file")
    warn_code("results file", rpath, data.get("provenance"))
    own = data.get("distributed", {}).get("run_id") if isinstance(data.get("distributed"), dict) else None
    require(
        own in (None, head.run_id), f"results file {str(rpath)!r} is of run {own}, and the journal of run {head.run_id}"
    )
    diff = compare(rep, data)
    if diff is None:
        names = [*STANDARD, *(["participants"] if all("participants" in r for r in data["runs"]) else [])]
        print(f"  results: equal to {rpath} ({', '.join(names)})")
    else:
        print(f"  results DIFFER from {rpath}: first difference: {diff}")
    return 0 if diff is None and rep.mismatch is None else 1
