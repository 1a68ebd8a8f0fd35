"""`dsarsa figures`: regenerate the paper's Figures 1-14 and our ablations in one task pool.

The command only wires the pipeline of `dsarsa.deploy.repro`: the figure table
(`specs`), the pool and the diagnostics (`running`), each figure drawn and measured
(`summary`, `plots`, `metrics`), and the report (`report`, with the verdicts of `rules`).
All curves of all selected figures are resolved, de-duplicated (Figure 3's k=5 curve is
Figure 2's) and run as one pool over `--jobs` processes; its only randomness is the
configs' seeds (run r of every curve uses seed + r).

Ctrl-C keeps what finished: the figures whose runs all completed are drawn, and
summary.json is written marked "incomplete" (exit 130, no report).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

from dsarsa.common.config import RunConfig
from dsarsa.common.errors import ConfigError, require
from dsarsa.common.fileio import atomic_write
from dsarsa.deploy.report import Progress
from dsarsa.deploy.repro import running
from dsarsa.deploy.repro.report import render
from dsarsa.deploy.repro.specs import Budget, cost, figure_runs, parse_only
from dsarsa.deploy.repro.summary import figure_entry, settings_rows, summary_head
from dsarsa.deploy.runcmd import expected_steps
from dsarsa.master.results import RunOutput, write_json

#: Figure 9's curves timed alone: the paper could not run MBS+R-max on the cliff.
TIMED = ("mbs-rmax", "dsarsa-k", "dsarsa-x")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="folder for the PNGs, CSVs and summary.json")
    p.add_argument("--report", help="write the reproduction report here (default: OUT/REPRODUCTION.md)")
    p.add_argument("--runs", type=int, default=10, help="runs per curve (default %(default)s, as the paper)")
    p.add_argument(
        "--only",
        help="comma-separated figures: 1-14, scope, early, prefill, switch, paper (all of those, the "
        "default); random (the random-delay experiment, beyond the paper: run only when named)",
    )
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes (default: all CPUs)")
    p.add_argument("--seed", type=int, default=0, help="root seed; run r of every curve uses seed+r")
    g = p.add_argument_group("budget (smaller than the paper's: for smoke tests)")
    g.add_argument("--episodes", type=int, help="maze episodes per run (paper: 100)")
    g.add_argument("--steps", type=int, help="cliff steps per run (paper: 3000)")
    g.add_argument("--max-steps", type=int, help="cap on a maze episode (default 10000)")


def _make_folder(folder: Path, flag: str) -> Path:
    """`folder`, made if it is missing (the folder holding it must exist), and writable;
    a ConfigError names `flag` and the folder."""
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{flag} folder {str(folder)!r} exists and is not a folder")
    parent = folder.parent if str(folder.parent) else Path(".")
    if not folder.exists() and not parent.is_dir():
        raise ConfigError(f"{flag} folder {str(folder)!r} cannot be made: {str(parent)!r} does not exist")
    folder.mkdir(exist_ok=True)
    if not os.access(folder, os.W_OK):
        raise ConfigError(f"{flag} folder {str(folder)!r} is not writable")
    return folder


def main(args: argparse.Namespace) -> int:
    with warnings.catch_warnings():  # all-NaN columns (a tiny budget) are expected, not errors
        warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)
        warnings.filterwarnings("ignore", "Degrees of freedom", RuntimeWarning)
        warnings.filterwarnings("ignore", "All-NaN slice", RuntimeWarning)
        return _main(args)


def _main(args: argparse.Namespace) -> int:
    require(args.runs >= 1, f"--runs must be >= 1, got {args.runs}")
    require(args.jobs >= 1, f"--jobs must be >= 1, got {args.jobs}")
    for name in ("episodes", "steps", "max_steps"):
        v = getattr(args, name)
        require(v is None or v >= 1, f"--{name.replace('_', '-')} must be >= 1, got {v}")
    figs = parse_only(args.only)
    report = Path(args.report) if args.report else Path(args.out) / "REPRODUCTION.md"
    require(not report.is_dir(), f"--report {str(report)!r} is a folder")
    out = _make_folder(Path(args.out), "--out")
    _make_folder(report.parent, "--report")
    budget = Budget(runs=args.runs, seed=args.seed, episodes=args.episodes, steps=args.steps, max_steps=args.max_steps)
    t_start = time.perf_counter()

    per_fig = {f.key: figure_runs(f, budget) for f in figs if f.kind != "drawing"}
    unique: dict[RunConfig, None] = {}
    for runs in per_fig.values():
        for run in runs.values():
            unique.setdefault(run.config)
    configs = sorted(unique, key=cost, reverse=True)
    tasks = [(cfg, r) for cfg in configs for r in range(budget.runs)]
    guess = sum(expected_steps(cfg) for cfg, _ in tasks)
    print(
        f"figures: {len(figs)} figure(s), {len(configs)} distinct curve(s), {len(tasks)} run(s) "
        f"on {min(args.jobs, max(len(tasks), 1))} process(es)",
        file=sys.stderr,
    )
    bar = Progress(guess, "figures")
    results: list[RunOutput | None] = [None] * len(tasks)

    def keep(i: int, res: RunOutput) -> None:
        results[i] = res

    interrupted = False
    try:
        running.run_pool(tasks, args.jobs, bar.advance, keep)
    except KeyboardInterrupt:
        interrupted = True
    bar.close()
    t_pool = time.perf_counter() - t_start
    by_cfg: dict[RunConfig, list[RunOutput | None]] = {}
    for (cfg, _), res in zip(tasks, results):
        by_cfg.setdefault(cfg, []).append(res)
    complete = {
        cfg: [o for o in outs if o is not None]  # the configs whose runs all finished
        for cfg, outs in by_cfg.items()
        if all(o is not None for o in outs)
    }

    summary = summary_head(budget, args.jobs)
    done = [r for r in results if r is not None]
    timing: dict = {
        "pool_seconds": t_pool,
        "tasks": len(tasks),
        "finished_tasks": len(done),
        "total_steps": int(sum(sum(r.record.episode_lengths) for r in done)),
    }
    # The diagnostics run on their own processes while this one draws the figures.
    diag_tasks = [] if interrupted else running.diagnostic_tasks(per_fig, budget.runs)
    t_diag = time.perf_counter()
    skipped = []
    try:
        with running.Diagnostics(diag_tasks, min(args.jobs, 2)) as diag:
            for f in figs:
                runs = per_fig.get(f.key, {})
                if not all(run.config in complete for run in runs.values()):
                    skipped.append(f.key)  # interrupted before all its runs finished
                    continue
                summary["figures"][f.key] = figure_entry(f, runs, complete, out)
                summary["settings"] += settings_rows(f.key, runs)
            if not interrupted:
                summary["diagnostics"] = diag.results()
                timing["diagnostics_seconds"] = time.perf_counter() - t_diag  # drawing included
    except KeyboardInterrupt:
        interrupted = True
    if not interrupted:
        try:
            if "fig9" in per_fig:
                fig9 = per_fig["fig9"]
                timing["cliff_one_run_seconds"] = {
                    cid: {"label": fig9[cid].label, "seconds": running.time_one_run(replace(fig9[cid].config, runs=1))}
                    for cid in TIMED
                }
                timing["cliff_steps_per_run"] = fig9["mbs-rmax"].config.steps
        except KeyboardInterrupt:
            interrupted = True
    summary["timing"] = timing
    summary["elapsed_seconds"] = time.perf_counter() - t_start  # all but writing the report

    if interrupted:
        summary["incomplete"] = True
        summary["skipped_figures"] = skipped
        write_json(out / "summary.json", summary)
        print(
            f"figures: interrupted after {len(done)} of {len(tasks)} runs; wrote {out / 'summary.json'} "
            f"(incomplete) and {len(summary['figures'])} figure(s) whose runs all finished"
            + (f", skipped {', '.join(skipped)}" if skipped else "")
            + "; no report",
            file=sys.stderr,
        )
        return 130

    atomic_write(report, render(summary, os.path.relpath(out, report.parent)))
    write_json(out / "summary.json", summary)
    print(
        f"figures: {len(figs)} figure(s) in {out}, report {report}; {len(tasks)} runs, "
        f"{timing['total_steps']:,} steps; pool {t_pool:.1f} s, elapsed "
        f"{summary['elapsed_seconds']:.1f} s"
    )
    return 0
