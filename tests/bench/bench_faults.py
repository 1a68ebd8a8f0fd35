"""Faults, shown: a lock-step `dsarsa up` whose processes are killed with SIGKILL mid-run,
compared value for value with `dsarsa run` (computed in this process).

    python tests/bench/bench_faults.py [--runs 1] [--out-dir DIR]

Part 1: one run of `dsarsa up --world cliff --delay 5 --algo dsarsa-x --kmax 7 --steps
6000`; slave 3 is killed at step 1500, the env service at 3000 and the router at 4500.
Part 2: the same flags, the whole tree (dsarsa up included) killed at step 3000, then
`dsarsa up --resume RUNDIR`. Each part prints its wall time, the twin's (no fault) wall
time, the recoveries the master recorded and whether the runs equal dsarsa run's.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dsarsa.deploy.compose import run_once
from dsarsa.deploy.runargs import ArgumentParser, add_run_arguments, config_from_args
from dsarsa.master.results import results

STANDARD = ("seed", "episode_returns", "episode_lengths", "step_rewards", "predicted_delay")
KILLS = (("slave3", 1500), ("env", 3000), ("router", 4500))


def standard(data: dict) -> list[dict]:
    return [{k: r[k] for k in STANDARD if k in r} for r in data["runs"]]


def up(args: list[str], out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "dsarsa.deploy.cli", "up", *args, "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def pids(out: Path) -> dict[str, int]:
    return json.loads(out.with_suffix(".run").joinpath("pids.json").read_text())


def follow(proc: subprocess.Popen, kills, out: Path, log: list[str]) -> None:
    """Read up's output; at each (name, step) kill that process."""
    todo = list(kills)
    for line in proc.stdout:
        log.append(line)
        while todo and f" step {todo[0][1]} " in line and line.strip().startswith("run 0 "):
            name, step = todo.pop(0)
            target = proc.pid if name == "up" else pids(out)[name]
            print(f"    SIGKILL {name} (pid {target}) at step {step}", flush=True)
            if name == "up":  # the whole tree, at once
                for p in [proc.pid, *pids(out).values()]:
                    try:
                        os.kill(p, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                proc.wait()
                return
            os.kill(target, signal.SIGKILL)
    proc.wait()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--out-dir", help="keep the run folders here (default: a temporary folder)")
    a = p.parse_args()
    flags = [
        "--world",
        "cliff",
        "--delay",
        "5",
        "--algo",
        "dsarsa-x",
        "--kmax",
        "7",
        "--steps",
        "6000",
        "--runs",
        str(a.runs),
    ]
    rp = ArgumentParser()
    add_run_arguments(rp)
    cfg = config_from_args(rp.parse_args([*flags, "--out", "unused.json"]))
    t = time.perf_counter()
    ref = results(cfg, [run_once(cfg, r) for r in range(cfg.runs)])
    print(f"dsarsa run twin (in process): {time.perf_counter() - t:.1f} s")
    folder = Path(a.out_dir or tempfile.mkdtemp(prefix="dsarsa-faults-"))
    folder.mkdir(parents=True, exist_ok=True)
    common = [*flags, "--progress-every", "500"]

    t = time.perf_counter()
    twin = up(common, folder / "twin.json")
    twin.communicate()
    base = time.perf_counter() - t
    print(f"dsarsa up, no fault: {base:.1f} s, rc {twin.returncode}")

    print("part 1: a slave, then the env service, then the router killed mid-run")
    out, log = folder / "part1.json", []
    t = time.perf_counter()
    proc = up(common, out)
    follow(proc, KILLS, out, log)
    took = time.perf_counter() - t
    data = json.loads(out.read_text())
    equal = standard(data) == standard(ref)
    events = [e for e in data["distributed"]["events"] if "rejoin" in e or "lost" in e or "resumed" in e]
    print(
        f"  rc {proc.returncode}, {took:.1f} s ({took - base:+.1f} s against no fault); "
        f"runs equal dsarsa run's: {equal}"
    )
    for e in events:
        print(f"    event: {e}")

    print("part 2: the whole tree killed (dsarsa up included), then dsarsa up --resume")
    out, log = folder / "part2.json", []
    t = time.perf_counter()
    proc = up(common, out)
    follow(proc, [("up", 3000)], out, log)
    time.sleep(1.0)
    resume = up(["--resume", str(out.with_suffix(".run"))], out)
    text, _ = resume.communicate()
    took = time.perf_counter() - t
    data = json.loads(out.read_text())
    equal2 = standard(data) == standard(ref)
    print(f"  resume rc {resume.returncode}, {took:.1f} s in all; runs equal dsarsa run's: {equal2}")
    for e in data["distributed"]["events"]:
        if "resumed" in e or "rejoined" in e:
            print(f"    event: {e}")
    check = subprocess.run(
        [sys.executable, "-m", "dsarsa.deploy.cli", "replay", str(out.with_suffix(".run"))],
        capture_output=True,
        text=True,
    )
    print(f"  dsarsa replay: rc {check.returncode}: {check.stdout.strip().splitlines()[-1]}")
    print(f"  run folders: {folder}")
    return 0 if equal and equal2 and proc.returncode != 0 and resume.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
