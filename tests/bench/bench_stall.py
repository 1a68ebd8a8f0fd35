"""The kmax 31 stall series: N `dsarsa up` runs in a row, none may fail.

    .venv/bin/python tests/bench/bench_stall.py [--runs 30] [--steps 3000] [--kmax 31]
        [--insecure] [--python OTHER/.venv/bin/python] [--keep-going] [--dir DIR]

Each run i (seed i, from 0) is, in a fresh run folder DIR/run_i.run:

    dsarsa up --world cliff --delay 5 --algo dsarsa-x --kmax 31 --steps 3000 --runs 1 \
        --seed i --out DIR/run_i.json

secure (mutual TLS, credentials, access control) as `dsarsa up` is by default, or plain TCP
with --insecure. The runs are sequential: one `dsarsa up` at a time has the machine. For each
the table gives the exit status, the wall time, steps/s (the results' runs[0].steps_per_s),
the master's resends (distributed.resent: step messages sent again because answers were
missing after --resend-ms), and the events that say a slave was silent or lost; a failed
run gives its error (the results' distributed.error, else the last line `dsarsa up` wrote
to stderr). The summary line has the failures, the median and p10 steps/s, the most
resends in one run and the total time. The series stops at the first failure unless
--keep-going. --python runs another interpreter, and so another tree (its `dsarsa`
package), for A/B comparisons of the transport settings. --json FILE writes every row.

Exit status: 0 if no run failed, 1 otherwise. Not a test: tests/bench is not collected.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STALL_WORDS = ("silent", "lost")


def percentile(values: list[float], q: float) -> float | None:
    """The q-th percentile (0-100) by linear interpolation, None for no values."""
    if not values:
        return None
    v = sorted(values)
    pos = (len(v) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (pos - lo)


def one_run(args: argparse.Namespace, folder: Path, seed: int) -> dict:
    out = folder / f"run_{seed}.json"
    cmd = [
        args.python,
        "-m",
        "dsarsa.deploy.cli",
        "up",
        "--world",
        "cliff",
        "--delay",
        "5",
        "--algo",
        "dsarsa-x",
        "--kmax",
        str(args.kmax),
        "--steps",
        str(args.steps),
        "--runs",
        "1",
        "--seed",
        str(seed),
        "--out",
        str(out),
        *args.extra,
    ]
    if args.insecure:
        cmd.append("--insecure")
    log = folder / f"run_{seed}.up.log"
    t0 = time.perf_counter()
    with open(log, "wb") as fh:
        # Its own process group, so that a run past --run-timeout is stopped whole.
        up = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            rc = up.wait(timeout=args.run_timeout)
            timed_out = False
        except subprocess.TimeoutExpired:
            timed_out = True
            up.terminate()  # SIGTERM: dsarsa up stops every role it started
            try:
                up.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait()
            rc = up.returncode
    wall = time.perf_counter() - t0
    row = {
        "seed": seed,
        "rc": rc,
        "wall_s": wall,
        "steps_per_s": None,
        "resent": None,
        "stall_events": [],
        "error": None,
        "out": str(out),
    }
    try:
        data = json.loads(out.read_text())
    except (OSError, ValueError):
        data = None
    if isinstance(data, dict):
        runs = data.get("runs") or []
        if runs and isinstance(runs[0], dict):
            row["steps_per_s"] = runs[0].get("steps_per_s")
        dist = data.get("distributed") or {}
        row["resent"] = dist.get("resent")
        row["stall_events"] = [e for e in dist.get("events", []) if any(w in e for w in STALL_WORDS)]
        row["error"] = dist.get("error")
        if not runs:
            row["error"] = row["error"] or "no run in the results"
    if timed_out:
        row["error"] = f"no end within --run-timeout {args.run_timeout:g} s (stopped)"
    elif rc != 0 and not row["error"]:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
        row["error"] = lines[-1][:200] if lines else f"exit status {rc}, no output"
    elif data is None and not row["error"]:
        row["error"] = "no results file"
    row["failed"] = rc != 0 or timed_out or row["steps_per_s"] is None or row["error"] is not None
    return row


def fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def print_row(row: dict) -> None:
    events = len(row["stall_events"])
    status = "FAIL" if row["failed"] else "ok"
    print(
        f"{row['seed']:>4}  {status:>4}  {row['rc']:>3}  {row['wall_s']:7.1f}  "
        f"{fmt(row['steps_per_s'], '8.1f'):>8}  {fmt(row['resent'], 'd'):>6}  {events:>6}  "
        f"{row['error'] or ''}",
        flush=True,
    )
    for e in row["stall_events"][:3]:
        print(f"{'':>6}event: {e}", flush=True)


def summarize(rows: list[dict], total: float) -> dict:
    ok = [r["steps_per_s"] for r in rows if not r["failed"] and r["steps_per_s"] is not None]
    resent = [r["resent"] for r in rows if r["resent"] is not None]
    return {
        "runs": len(rows),
        "failures": sum(r["failed"] for r in rows),
        "median_steps_per_s": statistics.median(ok) if ok else None,
        "p10_steps_per_s": percentile(ok, 10),
        "max_resent": max(resent) if resent else None,
        "runs_with_resends": sum(1 for r in resent if r),
        "stall_events": sum(len(r["stall_events"]) for r in rows),
        "runs_with_stall": sum(1 for r in rows if r["stall_events"]),
        "total_s": total,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=30, help="runs in a row (default %(default)s)")
    p.add_argument("--steps", type=int, default=3000, help="steps per run (default %(default)s)")
    p.add_argument("--kmax", type=int, default=31, help="dsarsa-x kmax (default %(default)s)")
    p.add_argument("--first-seed", type=int, default=0, help="seed of the first run (default %(default)s)")
    p.add_argument("--insecure", action="store_true", help="plain TCP (default: mutual TLS, as `dsarsa up`)")
    p.add_argument(
        "--python", default=sys.executable, help="interpreter whose dsarsa package runs `dsarsa up` (default: this one)"
    )
    p.add_argument("--keep-going", action="store_true", help="do not stop at the first failure")
    p.add_argument(
        "--run-timeout",
        type=float,
        default=900.0,
        help="seconds after which a run is stopped and counted failed (default %(default)s)",
    )
    p.add_argument("--dir", help="folder for the runs (default: a new temporary folder, kept)")
    p.add_argument("--json", help="write the rows and the summary to this file")
    p.add_argument("--label", default="", help="a name for this series in the summary")
    p.add_argument("extra", nargs="*", help="further `dsarsa up` flags, after --")
    args = p.parse_args(argv)
    if args.runs < 1 or args.steps < 1 or args.kmax < 0 or not args.run_timeout > 0:
        p.error("--runs and --steps must be at least 1, --kmax at least 0, --run-timeout positive")
    folder = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="bench_stall_"))
    folder.mkdir(parents=True, exist_ok=True)
    print(
        f"bench_stall{' ' + args.label if args.label else ''}: {args.runs} x dsarsa up --kmax "
        f"{args.kmax} --steps {args.steps} ({'insecure' if args.insecure else 'secure'}) "
        f"with {args.python}, in {folder}",
        flush=True,
    )
    print(
        f"{'seed':>4}  {'':>4}  {'rc':>3}  {'wall s':>7}  {'steps/s':>8}  {'resent':>6}  {'stalls':>6}  error",
        flush=True,
    )
    rows: list[dict] = []
    t0 = time.perf_counter()
    for i in range(args.runs):
        row = one_run(args, folder, args.first_seed + i)
        rows.append(row)
        print_row(row)
        if row["failed"] and not args.keep_going:
            print(f"stopped at the first failure (seed {row['seed']}); --keep-going runs on", flush=True)
            break
    s = summarize(rows, time.perf_counter() - t0)
    print(
        f"summary{' ' + args.label if args.label else ''}: {s['runs']} run(s), {s['failures']} failed; "
        f"steps/s median {fmt(s['median_steps_per_s'], '.1f')}, p10 {fmt(s['p10_steps_per_s'], '.1f')}; "
        f"resends max {fmt(s['max_resent'], 'd')} ({s['runs_with_resends']} run(s) with any); "
        f"stall events {s['stall_events']} in {s['runs_with_stall']} run(s); "
        f"total {s['total_s']:.0f} s",
        flush=True,
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps({"label": args.label, "args": vars(args), "summary": s, "rows": rows}, indent=1)
        )
    return 1 if s["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
