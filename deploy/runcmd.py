"""`dsarsa run`: a batch of in-process runs, spread over the CPUs, written as one JSON file."""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

from dsarsa.common.config import RunConfig
from dsarsa.common.errors import ConfigError
from dsarsa.deploy.compose import check_config, run_once
from dsarsa.deploy.report import Progress, summary
from dsarsa.deploy.runargs import add_run_arguments, check_out_path, config_from_args, defaulted
from dsarsa.master.results import RunOutput, write_json
from dsarsa.master.results import results as results_payload

_progress_queue = None


def _init_worker(q) -> None:
    global _progress_queue
    _progress_queue = q


def _work(cfg: RunConfig, run: int) -> RunOutput:
    q = _progress_queue
    return run_once(cfg, run, progress=(lambda n: q.put(n)) if q is not None else None)


def expected_steps(cfg: RunConfig) -> int:
    """A progress-bar total: exact for --steps, a rough guess for episodes."""
    if cfg.steps is not None:
        return cfg.steps
    assert cfg.episodes is not None, "resolve() sets --episodes or --steps"
    return 40 * cfg.episodes


def execute(
    tasks: Sequence[tuple[RunConfig, int]],
    jobs: int,
    on_progress: Callable[[int], None] | None = None,
    on_result: Callable[[int, RunOutput], None] | None = None,
) -> list[RunOutput | None]:
    """Run (config, run index) tasks on `jobs` processes; results in task order.

    On KeyboardInterrupt the finished results are kept (the rest stay None) and the
    interrupt is re-raised after the workers are stopped.
    """
    results: list[RunOutput | None] = [None] * len(tasks)
    if jobs <= 1 or len(tasks) == 1:
        for i, (cfg, run) in enumerate(tasks):
            results[i] = out = run_once(cfg, run, progress=on_progress)
            if on_result:
                on_result(i, out)
        return results
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(q,))
    try:
        pending = {pool.submit(_work, cfg, run): i for i, (cfg, run) in enumerate(tasks)}
        while pending:
            done, _ = wait(pending, timeout=0.1, return_when=FIRST_COMPLETED)
            _drain(q, on_progress)
            for fut in done:
                i = pending.pop(fut)
                results[i] = out = fut.result()
                if on_result:
                    on_result(i, out)
        _drain(q, on_progress)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return results


def _drain(q, on_progress) -> None:
    while True:
        try:
            n = q.get_nowait()
        except queue.Empty:
            return
        if on_progress:
            on_progress(n)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_run_arguments(p)
    p.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1, help="worker processes for the runs (default: all CPUs)"
    )


def main(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    check_config(cfg)  # a bad maze file fails here, once
    out = check_out_path(args.out)
    if args.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
    bar = Progress(expected_steps(cfg) * cfg.runs, f"{cfg.algo} {cfg.world}")
    t0 = time.perf_counter()
    outputs: list[RunOutput | None] = [None] * cfg.runs

    def keep(i: int, r: RunOutput) -> None:
        outputs[i] = r

    try:
        execute([(cfg, r) for r in range(cfg.runs)], min(args.jobs, cfg.runs), bar.advance, keep)
    except KeyboardInterrupt:
        bar.close()
        data = results_payload(cfg, outputs)
        write_json(out, data)
        print(f"interrupted: wrote {len(data['runs'])} finished run(s) of {cfg.runs} to {out}", file=sys.stderr)
        return 130
    except ConfigError as exc:  # a world that failed while it ran (a Gymnasium env)
        bar.close()
        data = results_payload(cfg, outputs)
        write_json(out, data)
        raise ConfigError(f"{exc}; wrote {len(data['runs'])} finished run(s) of {cfg.runs} to {out}") from None
    bar.close()
    data = results_payload(cfg, outputs)
    write_json(out, data)
    print(summary(data, time.perf_counter() - t0, defaulted(args)))
    print(f"  results: {out}")
    return 0
