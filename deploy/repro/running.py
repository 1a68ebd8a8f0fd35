"""Running: the figures' pool of (config, run) tasks, the diagnostics and the timing.

The pool is `dsarsa run`'s (deploy.runcmd.execute). The diagnostics need numbers a
RunRecord does not keep (every slave's confidence at each choice, each episode's start
state), so they re-run a few configs with `run_once` and watch its loop through
observers; the counterfactual learner is `run_once` with other LearnerOptions. Same
configs, same seeds: an observed run is the plain run.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import replace

from dsarsa.common.config import RunConfig
from dsarsa.common.messages import Feedback, Proposal, Proposals
from dsarsa.deploy.compose import run_once
from dsarsa.deploy.repro.metrics import curve_metrics, tie_counts, warmup_summary
from dsarsa.deploy.repro.specs import CurveRun, initial_delay
from dsarsa.deploy.runcmd import execute
from dsarsa.envsvc.build import build_world
from dsarsa.envsvc.worlds import Maze
from dsarsa.master.results import RunOutput
from dsarsa.slave.build import learner_options


def run_pool(
    tasks: Sequence[tuple[RunConfig, int]],
    jobs: int,
    on_progress: Callable[[int], None],
    on_result: Callable[[int, RunOutput], None],
) -> None:
    """Run every (config, run) task on `jobs` processes (Ctrl-C keeps what finished)."""
    if tasks:
        execute(tasks, min(jobs, len(tasks)), on_progress, on_result)


def time_one_run(cfg: RunConfig) -> float:
    """Seconds for run 0 of cfg, alone in this process (for "MBS+R-max is very slow"),
    timed the second time, so that loading the compiled kernel is not counted."""
    run_once(cfg, 0)
    t0 = time.perf_counter()
    run_once(cfg, 0)
    return time.perf_counter() - t0


# -- observers on run_once's loop ---------------------------------------------------------


class Choices:
    """Observer: each decision as (episode, step, chosen k, {k: confidence of slave k})."""

    def __init__(self):
        self.seen: list[tuple[int, int, int, dict[int, float]]] = []

    def __call__(self, fb: Feedback, proposals: Sequence[Proposal], chosen: Proposal | None) -> None:
        if chosen is not None:
            if type(proposals) is Proposals:  # a bank's: its lists, no object per slave
                conf = dict(zip(proposals.ks, proposals.confidences))
            else:
                conf = {p.k: p.confidence for p in proposals}
            self.seen.append((fb.episode, fb.step, chosen.k, conf))


class Starts:
    """Observer: the start state s_0 of each episode."""

    def __init__(self):
        self.states: list[int] = []

    def __call__(self, fb: Feedback, proposals: Sequence[Proposal], chosen: Proposal | None) -> None:
        if fb.step == 0:
            self.states.append(fb.state)


def _choices(cfg: RunConfig, runs: int) -> Iterator[tuple[int, int, int, dict[int, float]]]:
    """The decisions of runs 0..runs-1, one run in memory at a time."""
    for r in range(runs):
        watch = Choices()
        run_once(cfg, r, observers=(watch,))
        yield from watch.seen


def tie_share(cfg: RunConfig, runs: int, early: int = 10) -> dict:
    """dsarsa-x: `metrics.tie_counts` over the runs, for the curve's true k."""
    return tie_counts(_choices(cfg, runs), initial_delay(cfg.delay), early)


def warmup_diagnostic(cfg: RunConfig, runs: int) -> dict:
    """dsarsa-k on a maze: where do the steps go? For the paper's rule, the greedy-bootstrap
    counterfactual (LearnerOptions.warmup_bootstrap, diagnostic only) and --early-predict:
    `metrics.warmup_summary` of each."""
    world = build_world(cfg)
    assert isinstance(world, Maze), "the warm-up diagnostic runs on the noiseless W-maze"
    assert cfg.k is not None, "resolve() sets dsarsa-k's k"
    dist = world.distances()
    max_start = int(dist[list(world.starts)].max())
    greedy = replace(learner_options(cfg), warmup_bootstrap="greedy")
    out: dict = {"k": cfg.k, "runs": runs}
    for name, vcfg, options in (
        ("paper", cfg, None),
        ("greedy_bootstrap", cfg, greedy),
        ("early_predict", replace(cfg, early_predict=True), None),
    ):
        recs, start_dist = [], []
        for r in range(runs):
            starts = Starts()
            recs.append(run_once(vcfg, r, observers=(starts,), options=options).record)
            start_dist.append([int(dist[s]) for s in starts.states])
        out[name] = warmup_summary(recs, start_dist, cfg.k, max_start)
    return out


def told_diagnostic(cfg: RunConfig, runs: int) -> dict:
    """dsarsa-r told each command's arrival in advance (the bound on what knowing the
    delays is worth): `metrics.curve_metrics` of its runs."""
    return curve_metrics(cfg, [run_once(cfg, r, told=True).record for r in range(runs)])


# -- the diagnostics' tasks ------------------------------------------------------------------


def diagnostic_tasks(per_fig: dict[str, dict[str, CurveRun]], runs: int) -> list[tuple]:
    """(summary key, curve id or None, function, config, runs) for the selected figures:
    the warm-up diagnostic of Figure 2's dSARSA(λ)k, the ties of Figures 4 and 7, and the
    told dSARSA(λ)R of each random-delay figure (keyed by figure)."""
    tasks: list[tuple] = []
    if "fig2" in per_fig:
        tasks.append(("warmup_fig2", None, warmup_diagnostic, per_fig["fig2"]["dsarsa-k"].config, runs))
    for key in ("fig4", "fig7"):
        for cid, run in per_fig.get(key, {}).items():
            tasks.append((f"ties_{key}", cid, tie_share, run.config, runs))
    for key, fig in per_fig.items():
        if key.startswith("random-"):
            tasks.append(("told", key, told_diagnostic, fig["r-ack"].config, runs))
    return tasks


class Diagnostics:
    """The diagnostic tasks, run on `jobs` processes while the caller goes on (the figures
    are drawn meanwhile); `results()` waits for them: {key: result} or {key: {curve id:
    result}}. With one job they run in `results()`. Leaving the `with` block cancels what
    has not started."""

    def __init__(self, tasks: Sequence[tuple], jobs: int):
        self.tasks, self.jobs = list(tasks), jobs
        self._pool: ProcessPoolExecutor | None = None
        self._futures: list[Future] = []

    def __enter__(self) -> Diagnostics:
        if self.tasks and self.jobs > 1:
            self._pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=multiprocessing.get_context("spawn"))
            self._futures = [self._pool.submit(fn, cfg, runs) for _, _, fn, cfg, runs in self.tasks]
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)

    def results(self) -> dict:
        if self._pool is None:
            results = [fn(cfg, runs) for _, _, fn, cfg, runs in self.tasks]
        else:
            results = [f.result() for f in self._futures]
        out: dict = {}
        for (key, cid, *_), res in zip(self.tasks, results):
            if cid is None:
                out[key] = res
            else:
                out.setdefault(key, {})[cid] = res
        return out
