"""Benchmark: how dsarsa-x's cost grows with the world: steps/s and peak RSS against S.

dsarsa-x at kmax 15 (delay 5, the paper's maze settings), `run_once` for --steps steps, on
the W-maze, Taxi-v4 (gym:Taxi-v4; skipped with a note where Gymnasium or the gym: worlds
are missing) and open mazes of 900, 1,600, 2,500 and 10,000 cells (n x n grids of '.',
the goal 'G' in the top-left corner, the start 'S' in the bottom-right one, written to a
temporary maze file). Each case runs in a fresh subprocess: its steps/s is the median of
--repeats runs per CPU second of that process (time.process_time, so that other work on a
shared machine counts less; "wall" is the same median per wall-clock second), its peak RSS
the child's VmHWM (/proc/self/status), and "base" the VmHWM after the imports, before any
world or learner was built. Each run's time includes building its world and learner. The
growth columns are against the W-maze of the same table, measured in the same invocation.

Run: .venv/bin/python tests/bench/bench_scale.py [--steps N] [--repeats R]
Against an older checkout whose folders import at top level (common.config, master.engine):
     .venv/bin/python tests/bench/bench_scale.py --python OLD/.venv/bin/python --old OLD
(the old code's own model-size check decides which sizes it accepts; the others are shown
as refused, with its message). --modes times the bank's kernel compiled (numba) and
interpreted (Python lists, as a slave process runs it) on each maze in this process, and
checks that both give the same record. Not a test: tests/bench is not collected.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

CASES = ("wmaze", "gym:Taxi-v4", "maze30", "maze40", "maze50", "maze100")


def vm_hwm_kib() -> int:
    """This process's peak resident set size (VmHWM), in KiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    raise RuntimeError("no VmHWM in /proc/self/status")


def open_maze(n: int, folder: str) -> str:
    """An n x n open maze file: G top left, S bottom right."""
    rows = ["." * n for _ in range(n)]
    rows[0] = "G" + rows[0][1:]
    rows[-1] = rows[-1][:-1] + "S"
    path = os.path.join(folder, f"open{n}x{n}.txt")
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(rows) + "\n")
    return path


def world_spec(case: str, folder: str) -> str:
    return f"maze:{open_maze(int(case[4:]), folder)}" if case.startswith("maze") else case


def worker(case: str, steps: int, repeats: int, kmax: int, old: str | None, folder: str) -> dict:
    """Run one case `repeats` times in this (fresh) process; report S, rates and RSS."""
    if old is not None:
        sys.path.insert(0, old)
        from master.engine import run_once  # noqa: E402

        from common.config import RunConfig  # noqa: E402
        from common.config import checked_world as build_world
    else:
        from dsarsa.common.config import RunConfig  # noqa: E402
        from dsarsa.deploy.compose import run_once  # noqa: E402
        from dsarsa.envsvc.build import build_world  # noqa: E402

        if case.startswith("gym:"):
            try:
                import gymnasium  # noqa: F401
            except ImportError as exc:
                return {"skip": f"no Gymnasium here ({exc})"}
    base = vm_hwm_kib()
    try:
        cfg = RunConfig(
            world=world_spec(case, folder), algo="dsarsa-x", kmax=kmax, delay="5", steps=steps, runs=1
        ).resolve()
        world = build_world(cfg)
    except Exception as exc:  # a refused size, or a world this checkout does not have
        return {"skip": f"refused: {str(exc)[:150]}"}
    rates, walls = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = run_once(cfg, 0)
        steps = len(out.record.step_rewards)
        rates.append(steps / (time.process_time() - c0))
        walls.append(steps / (time.perf_counter() - t0))
    return {
        "S": world.n_states,
        "A": world.n_actions,
        "rates": rates,
        "walls": walls,
        "base_kib": base,
        "peak_kib": vm_hwm_kib(),
    }


def modes(steps: int, repeats: int, kmax: int, folder: str) -> None:
    """The bank compiled and interpreted on each maze, in this process."""
    from functools import partial

    from dsarsa.common.config import RunConfig
    from dsarsa.deploy import compose
    from dsarsa.envsvc.build import build_world
    from dsarsa.slave.build import build_learner

    print(
        f"bank kernel, compiled vs interpreted, dsarsa-x kmax {kmax}, {steps} steps, median of {repeats} "
        "(steps per CPU second)"
    )
    print(f"{'world':>8} {'S':>6} {'K*S*A':>8} {'compiled':>9} {'interp.':>8} {'ratio':>6}")
    try:
        for case in ("wmaze", "maze8", "maze16", "maze32", "maze50", "maze100"):
            cfg = RunConfig(
                world=world_spec(case, folder), algo="dsarsa-x", kmax=kmax, delay="5", steps=steps, runs=1
            ).resolve()
            world = build_world(cfg)
            rates, records = {}, []
            for form, compiled in (("compiled", True), ("interpreted", False)):
                compose.build_learner = partial(build_learner, compiled=compiled)
                r = []
                for _ in range(repeats):
                    c0 = time.process_time()
                    out = compose.run_once(cfg, 0)
                    r.append(len(out.record.step_rewards) / (time.process_time() - c0))
                rates[form] = statistics.median(r)
                records.append(out.record)
            assert records[0] == records[1], case  # the two modes are one learner
            ksa = cfg.n_slaves * world.n_states * world.n_actions
            c, i = rates["compiled"], rates["interpreted"]
            print(f"{case:>8} {world.n_states:>6} {ksa:>8} {c:>9,.0f} {i:>8,.0f} {c / i:>6.1f}")
    finally:
        compose.build_learner = build_learner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--kmax", type=int, default=15)
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, of {', '.join(CASES)}")
    ap.add_argument("--python", default=sys.executable, help="interpreter for the case processes")
    ap.add_argument(
        "--old", metavar="ROOT", default=None, help="an older checkout at ROOT, whose folders import at top level"
    )
    ap.add_argument("--modes", action="store_true", help="time the bank compiled vs interpreted instead")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--folder", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(a.worker, a.steps, a.repeats, a.kmax, a.old, a.folder)))
        return
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as folder:
        if a.modes:
            modes(a.steps, a.repeats, a.kmax, folder)
            return
        results = {}
        for case in a.cases.split(","):
            if case not in CASES:
                ap.error(f"--cases: {case!r} is not one of {', '.join(CASES)}")
            cmd = [
                a.python,
                os.path.abspath(__file__),
                "--worker",
                case,
                "--steps",
                str(a.steps),
                "--repeats",
                str(a.repeats),
                "--kmax",
                str(a.kmax),
                "--folder",
                folder,
            ]
            cmd += ["--old", a.old] if a.old else []
            out = subprocess.run(cmd, capture_output=True, text=True)
            if out.returncode != 0:
                results[case] = {"skip": f"failed (exit {out.returncode}): {out.stderr.strip()[-300:]}"}
            else:
                results[case] = json.loads(out.stdout)
    code = f"old checkout {a.old}" if a.old else "this checkout"
    print(
        f"dsarsa-x kmax {a.kmax}, delay 5, {a.steps} steps, median of {a.repeats}; {code}; "
        f"each case in a fresh process ({a.python})"
    )
    print(
        f"{'world':>12} {'S':>6} {'A':>2} {'steps/s':>8} {'wall':>8} {'us/step':>8} {'peak RSS MB':>11} "
        f"{'base MB':>7} {'S/S_w':>6} {'us/us_w':>7} {'RSS/RSS_w':>9}"
    )
    ref = results.get("wmaze")
    ref = None if ref is None or "skip" in ref else ref
    for case, r in results.items():
        if "skip" in r:
            print(f"{case:>12}  skipped: {r['skip']}")
            continue
        rate = statistics.median(r["rates"])
        us, peak, base = 1e6 / rate, r["peak_kib"] / 1024, r["base_kib"] / 1024
        growth = (
            ""
            if ref is None
            else f" {r['S'] / ref['S']:>6.0f} {us * statistics.median(ref['rates']) / 1e6:>7.2f} "
            f"{r['peak_kib'] / ref['peak_kib']:>9.2f}"
        )
        wall = statistics.median(r["walls"])
        print(
            f"{case:>12} {r['S']:>6} {r['A']:>2} {rate:>8,.0f} {wall:>8,.0f} {us:>8.0f} {peak:>11.1f} "
            f"{base:>7.1f}{growth}"
        )


if __name__ == "__main__":
    main()
