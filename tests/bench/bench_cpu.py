"""CPU and wake-ups per step of every process: the service's roles against the bare floor.

    .venv/bin/python tests/bench/bench_cpu.py [--kmax 15] [--steps 4000] [--secure]
        [--slaves-per-process G] [--repeat 3] [--python OTHER/.venv/bin/python]

For each repeat: (1) the floor of bench_distributed (a driver, an env echo and kmax+1
slave echoes behind a router, plain TCP), its processes' CPU read from /proc when the
driver starts stepping and when it is done; (2) `dsarsa up` on the cliff with dsarsa-x,
lock-step, its processes' CPU read at the master's progress lines (every 250 steps), over
the steps from the 1,000th to the last line, so start-up is not counted. CPU is user +
system time (/proc/PID/stat, 10 ms ticks) over the steps; wake-ups are the voluntary
context switches of all the process's threads. `--python` runs `dsarsa up` of another
tree (its venv), alternating with this one, for a before/after table in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from bench_distributed import start_router  # noqa: E402  (this folder: the floor's router)

from dsarsa.deploy.up import free_endpoint  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")
DISTRIBUTED = Path(__file__).with_name("bench_distributed.py")
PROGRESS = re.compile(r"run 0 step (\d+) ")


def cpu(pid: int) -> tuple[float, int]:
    """(user + system seconds, voluntary context switches of all threads) of `pid`."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    seconds = (int(fields[11]) + int(fields[12])) / TICK
    switches = 0
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{task}/status") as f:
                for line in f:
                    if line.startswith("voluntary_ctxt_switches"):
                        switches += int(line.split()[1])
        except FileNotFoundError:
            pass
    return seconds, switches


def children(pid: int) -> dict[int, str]:
    """The child processes of `pid`, by role (router, env, master, slave K or slaves LO-HI)."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            if ppid != pid:
                continue
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
        except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
            continue
        args = [a.decode() for a in argv if a]
        role = next((a for a in args if a in ("router", "envsvc", "master", "slave")), None)
        if role == "slave":
            role = "slave " + args[args.index("--k") + 1]
        if role is not None:
            out[int(entry)] = "env" if role == "envsvc" else role
    return out


def snapshot(pids: dict[int, str]) -> dict[int, tuple[float, int]]:
    got = {}
    for pid in pids:
        try:
            got[pid] = cpu(pid)
        except (FileNotFoundError, ProcessLookupError):
            pass
    return got


def per_step(pids, a, b, steps: int) -> dict[str, tuple[float, float]]:
    """Role -> (µs of CPU per step, wake-ups per step) between snapshots a and b."""
    out = {}
    for pid, role in pids.items():
        if pid in a and pid in b:
            out[role] = ((b[pid][0] - a[pid][0]) / steps * 1e6, (b[pid][1] - a[pid][1]) / steps)
    return out


def service(python: str, kmax: int, steps: int, secure: bool, group: int, folder: Path):
    """One `dsarsa up` run: (steps/s, {role: (µs/step, wake-ups/step)})."""
    out = Path(tempfile.mkdtemp(dir=folder)) / "up.json"
    flags = ["--listen", free_endpoint("tls")] if secure else ["--insecure", "--listen", free_endpoint("tcp")]
    if group > 1:
        flags += ["--slaves-per-process", str(group)]
    cmd = [python, "-m", "dsarsa.deploy.cli", "up", "--world", "cliff", "--algo", "dsarsa-x"]
    cmd += ["--kmax", str(kmax), "--steps", str(steps), "--runs", "1", "--progress-every", "250", "--out", str(out)]
    up = subprocess.Popen(cmd + flags, cwd=folder, stdout=subprocess.PIPE, text=True, start_new_session=True)
    pids: dict[int, str] = {}
    first = last = None
    try:
        for line in up.stdout:  # type: ignore[union-attr]
            m = PROGRESS.search(line)
            if not m:
                continue
            step = int(m[1])
            if step >= steps:
                break  # the last line: the run is over, its report follows
            if first is None and step >= 1000:
                pids = children(up.pid)
                first = (step, snapshot(pids))
            elif first is not None:
                last = (step, snapshot(pids))
        up.wait(timeout=120)
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGTERM)
            up.wait(30)
    if first is None or last is None:
        raise RuntimeError(f"dsarsa up ({python}) printed too few progress lines")
    data = json.loads(out.read_text())
    rate = data["runs"][0]["steps_per_s"]
    return rate, per_step(pids, first[1], last[1], last[0] - first[0])


def floor(kmax: int, steps: int, peer: bool = False):
    """The floor of bench_distributed: (steps/s, {role: (µs/step, wake-ups/step)});
    `peer`: its echoes dial the driver directly, with no router in the step's path."""
    endpoint = free_endpoint("tcp")
    router = start_router(endpoint)
    procs = []
    extra = ["--peer"] if peer else []
    try:
        if peer:
            endpoint = free_endpoint("tcp")  # the driver's own
        driver = subprocess.Popen(
            [sys.executable, str(DISTRIBUTED), "--drive", str(kmax + 1), "--connect", endpoint, "--steps", str(steps)]
            + extra,
            stdout=subprocess.PIPE,
            text=True,
        )
        procs = [
            subprocess.Popen([sys.executable, str(DISTRIBUTED), "--echo", str(k), "--connect", endpoint, *extra])
            for k in range(-1, kmax + 1)
        ]
        procs.append(driver)
        pids = {driver.pid: "master", procs[0].pid: "env"}
        if not peer:
            pids[router.pid] = "router"
        pids.update({p.pid: f"slave {k}" for k, p in zip(range(kmax + 1), procs[1:])})
        a = b = None
        rate = 0.0
        for line in driver.stdout:  # type: ignore[union-attr]
            if line.startswith("go"):
                a = snapshot(pids)
            elif line.startswith("["):
                b = snapshot(pids)
                rate = float(line.strip("[]\n").split(",")[0])
                break
        driver.wait(60)
        if a is None or b is None:
            raise RuntimeError("the floor's driver printed no result")
        return rate, per_step(pids, a, b, steps)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
        os.killpg(router.pid, signal.SIGKILL)
        router.wait()


def summary(rate: float, roles: dict[str, tuple[float, float]]) -> dict[str, float]:
    slaves = [v for r, v in roles.items() if r.startswith("slave")]
    n = len(slaves)
    return {
        "steps/s": rate,
        "router": roles.get("router", (float("nan"), 0))[0],
        "master": roles.get("master", (float("nan"), 0))[0],
        "env": roles.get("env", (float("nan"), 0))[0],
        "slave": statistics.median(v[0] for v in slaves) if n else float("nan"),
        "slaves": sum(v[0] for v in slaves),
        "total": sum(v[0] for v in roles.values()),
        "wake master": roles.get("master", (0, float("nan")))[1],
        "wake slave": statistics.median(v[1] for v in slaves) if n else float("nan"),
        "wake router": roles.get("router", (0, float("nan")))[1],
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--kmax", type=int, default=15)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--secure", action="store_true", help="the service on mutual TLS (the floor stays plain TCP)")
    p.add_argument("--slaves-per-process", type=int, default=1, metavar="G")
    p.add_argument("--python", action="append", default=[], help="another tree's python, run alternately")
    p.add_argument("--no-floor", action="store_true")
    p.add_argument("--floor-only", action="store_true", help="no service run")
    p.add_argument("--peer-floor", action="store_true", help="also the floor with peer links and no router")
    args = p.parse_args()
    trees = [] if args.floor_only else [sys.executable, *args.python]
    names = (
        ["floor"] * (not args.no_floor) + ["peer floor"] * args.peer_floor + [f"tree {i}" for i in range(len(trees))]
    )
    got: dict[str, list[dict[str, float]]] = {n: [] for n in names}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            if not args.no_floor:
                got["floor"].append(summary(*floor(args.kmax, args.steps)))
            if args.peer_floor:
                got["peer floor"].append(summary(*floor(args.kmax, args.steps, peer=True)))
            order = list(enumerate(trees)) if i % 2 == 0 else list(reversed(list(enumerate(trees))))
            for j, python in order:
                rate, roles = service(python, args.kmax, args.steps, args.secure, args.slaves_per_process, Path(tmp))
                got[f"tree {j}"].append(summary(rate, roles))
    print(
        f"kmax {args.kmax}, {'secure' if args.secure else 'insecure'}, G {args.slaves_per_process}: "
        f"medians of {args.repeat}; CPU in µs per step, wake-ups per step"
    )
    for i, python in enumerate(trees):
        print(f"  tree {i}: {python}")
    cols = list(next(iter(got.values()))[0])
    print(f"{'':10}" + "".join(f"{c:>13}" for c in cols))
    for name, rows in got.items():
        print(f"{name:10}" + "".join(f"{statistics.median(r[c] for r in rows):>13,.1f}" for c in cols))
    return 0


if __name__ == "__main__":
    sys.exit(main())
