"""Random delays over the bus: the learners in real time on a jittered link.

    .venv/bin/python tests/bench/bench_random_tick.py [--runs 3] [--steps 3000] [--seed 0]
        [--only NAME,...] [--gamma G] [--insecure] [--dir DIR] [--json FILE]

Each row is one `dsarsa up` (secure unless --insecure), on the cliff in real time:

    dsarsa up --world cliff --delay 0 --tick-ms 10 --link-latency-ms 25:12 \\
        --steps STEPS --runs RUNS --seed SEED --out DIR/NAME.json  LEARNER FLAGS

so the control delay is the link's own: each master-env message is held 25 ± 12 ms and
the env advances every 10 ms with the newest command. The rows without jitter hold every
message 25 ms. `--gamma G` gives every learner the discount G (default: the paper's
cliff γ). For each row: the exit status, the reward per step (mean ± sd over runs),
the delay the commands met (the results' experienced_delay: its spread, 5th-95th
percentile, and its mode), the share of steps at which dSARSA(λ)X chose the mode, and the
wall time. Real time is not reproducible: the same seed gives another run.

Exit status: 0 if every `dsarsa up` succeeded, 1 otherwise. Not a test: tests/bench is not
collected.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

JITTER, STEADY = "25:12", "25"
ROWS = {
    "x-jitter": (JITTER, ["--algo", "dsarsa-x", "--kmax", "9"]),
    "r-ack-jitter": (JITTER, ["--algo", "dsarsa-r", "--kmax", "9", "--ack"]),
    "r-jitter": (JITTER, ["--algo", "dsarsa-r", "--kmax", "9"]),
    "k5-jitter": (JITTER, ["--algo", "dsarsa-k", "--k", "5"]),
    "x-steady": (STEADY, ["--algo", "dsarsa-x", "--kmax", "7"]),
    "r-ack-steady": (STEADY, ["--algo", "dsarsa-r", "--kmax", "7", "--ack"]),
}


def percentile(values: list[int], q: float) -> int:
    v = sorted(values)
    return v[min(len(v) - 1, int(round((len(v) - 1) * q / 100.0)))]


def one_row(args: argparse.Namespace, name: str, folder: Path) -> dict:
    latency, flags = ROWS[name]
    out = folder / f"{name}.json"
    run = f"--world cliff --delay 0 --tick-ms 10 --link-latency-ms {latency} --steps {args.steps} --runs {args.runs}"
    cmd = [args.python, "-m", "dsarsa.deploy.cli", "up", *run.split(), "--seed", str(args.seed), "--out", str(out)]
    cmd += [*flags, *(["--gamma", str(args.gamma)] if args.gamma is not None else [])]
    cmd += ["--insecure"] if args.insecure else []
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    row: dict = {"name": name, "link": latency, "flags": " ".join(flags), "rc": proc.returncode}
    row["seconds"] = time.perf_counter() - t0
    if proc.returncode != 0 or not out.exists():
        row["error"] = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        return row
    runs = json.loads(out.read_text())["runs"]
    per_run = [statistics.fmean(r["step_rewards"]) for r in runs]
    row["reward"] = statistics.fmean(per_run)
    row["reward_sd"] = statistics.stdev(per_run) if len(per_run) > 1 else 0.0
    met = [d for r in runs for d in r.get("experienced_delay", []) if d >= 0]
    if met:
        mode = Counter(met).most_common(1)[0][0]
        row["delay_p5"], row["delay_p95"], row["delay_mode"] = percentile(met, 5), percentile(met, 95), mode
        chosen = [k for r in runs for k in r.get("predicted_delay", [])]
        if chosen:
            row["chose_mode"] = sum(k == mode for k in chosen) / len(chosen)
    return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", help=f"comma-separated rows of {', '.join(ROWS)}")
    p.add_argument("--gamma", type=float, help="every learner's discount (default: the paper's)")
    p.add_argument("--insecure", action="store_true")
    p.add_argument("--python", default=sys.executable)
    p.add_argument("--dir", help="where the results go (default: a temporary folder)")
    p.add_argument("--json", help="write every row here")
    args = p.parse_args()
    names = list(ROWS) if not args.only else [n.strip() for n in args.only.split(",")]
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        p.error(f"--only: unknown rows {unknown} (rows: {', '.join(ROWS)})")
    folder = Path(args.dir or tempfile.mkdtemp(prefix="bench_random_tick_"))
    folder.mkdir(parents=True, exist_ok=True)
    print(
        "| row | link ms | learner | status | reward per step | delay met p5-p95 (mode) | X chose the mode | wall s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    rows, failed = [], 0
    for name in names:
        row = one_row(args, name, folder)
        rows.append(row)
        failed += row["rc"] != 0
        if "error" in row:
            print(
                f"| {name} | {row['link']} | {row['flags']} | {row['rc']}: {row['error']} | | | | "
                f"{row['seconds']:.0f} |"
            )
            continue
        met = f"{row['delay_p5']}-{row['delay_p95']} ({row['delay_mode']})" if "delay_mode" in row else "n/a"
        chose = f"{row['chose_mode']:.0%}" if "chose_mode" in row else ""
        print(
            f"| {name} | {row['link']} | {row['flags']} | 0 | {row['reward']:.2f} ± {row['reward_sd']:.2f} | "
            f"{met} | {chose} | {row['seconds']:.0f} |",
            flush=True,
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    print(f"{len(rows)} row(s), {failed} failed; results in {folder}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
