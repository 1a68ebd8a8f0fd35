"""Distributed steps/s and decision latency against the bare Zenoh floor of the same shape.

    .venv/bin/python tests/bench/bench_distributed.py [--steps 2000] [--kmax 0,5,15,31] [--secure] [--journal]

For each kmax: (1) the floor: a driver and one env echo plus kmax+1 slave echo processes,
each step a 50-byte put to the env echo and its answer, then one put fanned out to the
slave echoes and their kmax+1 answers (the master's step, with no learning or codec), on
plain TCP; (2) `dsarsa up --insecure` (plain TCP too) on the cliff with dsarsa-x and that
kmax, lock-step; (3) with --secure, the same `dsarsa up` on mutual TLS with its per-run
credentials and access control; (4) with --journal, the insecure `dsarsa up` with
--no-journal, against (2), which writes its run journal as `dsarsa up` does by default
(the two alternate their order from one repeat to the next). Decision latency is the
master's time from an observation's arrival to the arrival of the last proposal its step
waited for (the service's results) and the driver's from its fan-out put to its last
answer (the floor). Ratios are medians of the per-repeat pair ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dsarsa.common.transport import Link, open_session, zenoh  # noqa: E402  (zenoh via the one module that imports it)
from dsarsa.deploy.up import free_endpoint  # noqa: E402

PAYLOAD = b"x" * 50


def echo(k: int, endpoint: str, callback: bool = False, peer: bool = False) -> None:
    """A slave (k >= 0) or env (k = -1) echo: answer each put on bench/<role> at once;
    `peer`: a peer that dials the driver, with no router between them."""
    role = "env" if k < 0 else "fan"
    with open_session(Link("peer" if peer else "client", (endpoint,))) as s:
        if callback:
            inbox: queue.SimpleQueue = queue.SimpleQueue()
            sub = s.declare_subscriber(f"bench/{role}", (lambda x: inbox.put(x), inbox))
            recv = inbox.get
        else:
            sub = s.declare_subscriber(f"bench/{role}", zenoh.handlers.FifoChannel(64))
            recv = sub.recv
        pub = s.declare_publisher(f"bench/back/{role}/{k}")
        token = s.liveliness().declare_token(f"bench/alive/{role}/{k}")
        while True:
            sample = recv()
            if sample.payload.to_bytes() == b"stop":
                break
            pub.put(PAYLOAD)
        token.undeclare()


def drive(n: int, endpoint: str, steps: int, peer: bool = False) -> None:
    """The floor's master: print steps/s and fan-out/fan-in p50/p99 (ms) as JSON;
    `peer`: a peer listening on `endpoint`, which the echoes dial."""
    with open_session(Link("peer", listen=(endpoint,)) if peer else Link("client", (endpoint,))) as s:
        back = s.declare_subscriber("bench/back/**", zenoh.handlers.FifoChannel(256))
        tokens: queue.SimpleQueue = queue.SimpleQueue()
        alive = s.liveliness().declare_subscriber("bench/alive/**", (lambda x: tokens.put(x), tokens), history=True)
        seen = 0
        while seen < n + 1:  # readiness: every token, 30 s at most
            if tokens.get(timeout=30).kind == zenoh.SampleKind.PUT:
                seen += 1
        env, fan = s.declare_publisher("bench/env"), s.declare_publisher("bench/fan")
        lat = []
        print("go", flush=True)  # bench_cpu reads the processes' CPU from here
        t0 = time.perf_counter()
        for _ in range(steps):
            env.put(PAYLOAD)
            back.recv()
            t = time.perf_counter()
            fan.put(PAYLOAD)
            for _ in range(n):
                back.recv()
            lat.append(time.perf_counter() - t)
        elapsed = time.perf_counter() - t0
        lat.sort()
        print(json.dumps([steps / elapsed, lat[len(lat) // 2] * 1e3, lat[int(len(lat) * 0.99)] * 1e3]), flush=True)
        time.sleep(0.3)  # the echoes live on while bench_cpu reads their CPU
        env.put(b"stop")
        fan.put(b"stop")
        alive.undeclare()


def floor(n: int, endpoint: str, steps: int, callback: bool = False) -> tuple[float, float, float]:
    """Every floor process is a child with its own group, killed at the end whatever happens."""
    extra = ["--callback"] if callback else []
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "--echo", str(k), "--connect", endpoint, *extra], start_new_session=True
        )
        for k in range(-1, n)
    ]
    driver = subprocess.Popen(
        [sys.executable, __file__, "--drive", str(n), "--connect", endpoint, "--steps", str(steps)],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, _ = driver.communicate(timeout=60 + steps / 50)
        return tuple(json.loads(out.strip().splitlines()[-1]))
    finally:
        for p in [driver, *procs]:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def distributed(
    kmax: int,
    steps: int,
    folder: Path,
    secure: bool,
    journal: bool = True,
    python: str = sys.executable,
    group: int = 1,
) -> tuple[float, float, float]:
    """One `dsarsa up`: secure (mutual TLS, credentials, access control) or --insecure (plain
    TCP); with its run journal (the default) or --no-journal; of the tree whose venv's
    python is `python`; with `group` slaves a process (--slaves-per-process)."""
    mode = ("secure" if secure else "insecure") + ("" if journal else "-nojournal")
    out = Path(tempfile.mkdtemp(prefix=f"up-k{kmax}-{mode}-", dir=folder)) / "up.json"  # fresh: no stale result
    flags = ["--listen", free_endpoint("tls")] if secure else ["--insecure", "--listen", free_endpoint("tcp")]
    flags += [] if journal else ["--no-journal"]
    flags += ["--slaves-per-process", str(group)] if group > 1 else []
    up = subprocess.Popen(
        [
            python,
            "-m",
            "dsarsa.deploy.cli",
            "up",
            "--world",
            "cliff",
            "--algo",
            "dsarsa-x",
            "--kmax",
            str(kmax),
            "--steps",
            str(steps),
            "--runs",
            "1",
            *flags,
            "--progress-every",
            str(10**9),
            "--out",
            str(out),
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
    )
    try:
        up.wait(timeout=120 + steps / 20)
    except subprocess.TimeoutExpired:
        up.terminate()  # SIGTERM: dsarsa up stops every role it started
        up.wait(30)
        raise RuntimeError(f"dsarsa up ({mode}) at kmax {kmax} took longer than {120 + steps / 20:.0f} s") from None
    data = json.loads(out.read_text()) if out.exists() else {}
    if not data.get("runs"):
        kept = Path(tempfile.mkdtemp(prefix=f"dsarsa-bench-k{kmax}-{mode}-"))
        if out.with_suffix(".run").exists():
            shutil.copytree(out.with_suffix(".run"), kept / "logs")
        raise RuntimeError(
            f"dsarsa up ({mode}) failed at kmax {kmax} with status {up.returncode}: "
            f"{data.get('distributed', {}).get('error')} (every role's log kept in {kept}/logs)"
        )
    run = data["runs"][0]
    return run["steps_per_s"], run["decision_ms"]["p50"], run["decision_ms"]["p99"]


def start_router(endpoint: str) -> subprocess.Popen:
    """A plain-TCP router of the floor's own on `endpoint`, once it says it is ready."""
    router = subprocess.Popen(
        [sys.executable, "-m", "dsarsa.deploy.cli", "router", "--listen", endpoint, "--insecure"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    router.stdout.readline()  # type: ignore[union-attr]  # "ready ..."
    return router


def floor_once(kmax: int, steps: int, callback: bool) -> tuple[float, float, float]:
    """The floor at one kmax, behind a router of its own (as `dsarsa up` has), on plain TCP."""
    endpoint = free_endpoint("tcp")
    router = start_router(endpoint)
    try:
        return floor(kmax + 1, endpoint, steps, callback)
    finally:
        os.killpg(router.pid, signal.SIGTERM)
        try:
            router.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(router.pid, signal.SIGKILL)
            router.wait()


def median(xs: list[float]) -> float:
    return float(statistics.median(xs)) if xs else float("nan")


def medians(runs: list[tuple[float, float, float]], width: int) -> str:
    """Median steps/s, p50 and p99 ms of a list of runs."""
    m = [median([r[i] for r in runs]) for i in range(3)]
    return f"{m[0]:>{width},.0f} {m[1]:>7.2f} {m[2]:>7.2f}"


def ratio(num: list[tuple[float, float, float]], den: list[tuple[float, float, float]]) -> str:
    """Median and range of the per-repeat steps/s ratios num/den."""
    pairs = sorted(a[0] / b[0] for a, b in zip(num, den))
    if not pairs:
        return "-"
    return f"{median(pairs):.2f} ({pairs[0]:.2f}-{pairs[-1]:.2f})"


def compare(args) -> int:
    """--compare: per kmax and repeat, the floor, then every (tree, G, security) in an order
    that alternates from one repeat to the next; one row each: medians, and the median of
    the per-repeat ratios to the floor."""
    trees = [sys.executable, *args.python]
    groups = [int(g) for g in args.slaves_per_process.split(",")]
    configs = [(t, g, sec) for t in range(len(trees)) for g in groups for sec in (False, True)]
    if not args.groups_every_tree:
        configs = [c for c in configs if c[0] == 0 or c[1] == 1]  # other trees: one process per slave
    for i, t in enumerate(trees):
        print(f"tree {i}: {t}", flush=True)
    print(
        f"medians of {args.repeat} repeats of {args.steps} steps; /floor: median of the per-repeat ratios", flush=True
    )
    print(f"{'kmax':>4} {'run':<22} {'steps/s':>8} {'p50 ms':>7} {'p99 ms':>7} {'/floor':>18} {'p99/floor p99':>13}")
    with tempfile.TemporaryDirectory() as tmp:
        for kmax in [int(k) for k in args.kmax.split(",")]:
            fl: list = []
            got: dict = {c: [] for c in configs}
            for i in range(args.repeat):
                fl.append(floor_once(kmax, args.steps, False))
                for c in configs if i % 2 == 0 else list(reversed(configs)):
                    t, g, sec = c
                    try:
                        got[c].append(distributed(kmax, args.steps, Path(tmp), sec, python=trees[t], group=g))
                    except Exception as exc:
                        print(f"{kmax:>4} tree {t} G {g} {'secure' if sec else 'insecure'}: {exc}", flush=True)
                        got[c].append(None)
            print(f"{kmax:>4} {'floor':<22} {medians(fl, 8)}", flush=True)
            for c, runs in got.items():
                t, g, sec = c
                pairs = [(r, f) for r, f in zip(runs, fl) if r is not None]
                name = f"tree {t} G {g} {'secure' if sec else 'insecure'}"
                if not pairs:
                    print(f"{kmax:>4} {name:<22} failed", flush=True)
                    continue
                p99 = median([r[2] / f[2] for r, f in pairs])
                print(
                    f"{kmax:>4} {name:<22} {medians([r for r, _ in pairs], 8)} "
                    f"{ratio([r for r, _ in pairs], [f for _, f in pairs]):>18} {p99:>13.2f}",
                    flush=True,
                )
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--kmax", default="0,5,15,31")
    p.add_argument(
        "--repeat",
        type=int,
        default=3,
        help="repeats per kmax, each a floor run then each service run; medians are printed (default 3)",
    )
    p.add_argument("--floor-only", action="store_true", help="measure the floor only")
    p.add_argument(
        "--keep-going",
        action="store_true",
        help="drop a repeat in which a run fails (it is reported) instead of the kmax",
    )
    p.add_argument("--no-floor", action="store_true", help="skip the floor (e.g. for the journal's A/B pairs alone)")
    p.add_argument(
        "--secure",
        action="store_true",
        help="also a secure (mutual TLS) service run each repeat, against the insecure one",
    )
    p.add_argument(
        "--journal",
        action="store_true",
        help="also an insecure service run with --no-journal each repeat, and the journal's "
        "cost: steps/s with the journal over steps/s without",
    )
    p.add_argument("--echo", type=int, help=argparse.SUPPRESS)
    p.add_argument("--drive", type=int, help=argparse.SUPPRESS)
    p.add_argument("--callback", action="store_true", help="floor echoes receive through a queue callback")
    p.add_argument("--connect", help=argparse.SUPPRESS)
    p.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)
    p.add_argument(
        "--compare",
        action="store_true",
        help="one row per tree, G and security against the floor (with --python and --slaves-per-process)",
    )
    p.add_argument("--python", action="append", default=[], help="with --compare: another tree's python")
    p.add_argument("--slaves-per-process", default="1", help="with --compare: the G to run, e.g. 1,8")
    p.add_argument(
        "--groups-every-tree",
        action="store_true",
        help="with --compare: run every G on every tree (by default only the first runs G > 1)",
    )
    args = p.parse_args()
    if args.compare:
        return compare(args)
    if args.drive is not None:
        drive(args.drive, args.connect, args.steps, args.peer)
        return 0
    if args.echo is not None:
        echo(args.echo, args.connect, args.callback, args.peer)  # SIGTERM keeps its default: it kills
        return 0
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(143))
    modes = [] if args.floor_only else [False, True] if args.secure else [False]
    names = "/".join(["floor", "insecure", "secure"][: len(modes) + 1])
    if args.journal and modes:
        modes.append("nojournal")
        names += "/no-journal"
    print(
        f"median of {args.repeat} alternated {names} runs of {args.steps} steps each "
        "(ratios: steps/s, median and range over repeats)",
        flush=True,
    )
    head = f"{'kmax':>4} {'floor steps/s':>13} {'p50 ms':>7} {'p99 ms':>7}"
    if modes:
        head += f" | {'insecure steps/s':>16} {'p50 ms':>7} {'p99 ms':>7} | {'/floor':<16}"
    if True in modes:
        head += f" | {'secure steps/s':>14} {'p50 ms':>7} {'p99 ms':>7} | /insecure"
    if "nojournal" in modes:
        head += f" | {'no-journal steps/s':>18} {'p50 ms':>7} {'p99 ms':>7} | journal/no-journal"
    print(head.rstrip(), flush=True)
    failed = False
    with tempfile.TemporaryDirectory() as tmp:
        for kmax in [int(k) for k in args.kmax.split(",")]:
            fl, sv = [], {m: [] for m in modes}
            dropped = 0
            try:
                for i in range(args.repeat):
                    try:
                        got = [] if args.no_floor else [floor_once(kmax, args.steps, args.callback)]
                        order = (
                            modes
                            if i % 2 == 0 or "nojournal" not in modes
                            else ["nojournal", *[m for m in modes if m != "nojournal"]]
                        )
                        runs = {
                            mode: distributed(kmax, args.steps, Path(tmp), mode is True, journal=mode != "nojournal")
                            for mode in order
                        }
                    except Exception as exc:
                        if not args.keep_going:
                            raise
                        dropped += 1  # the whole repeat, so that the pairs stay pairs
                        print(f"{kmax:>4} repeat {i} dropped: {type(exc).__name__}: {exc}", flush=True)
                        continue
                    fl += got
                    for mode, r in runs.items():
                        sv[mode].append(r)
            except Exception as exc:  # report it and go on with the next kmax
                print(f"{kmax:>4} failed: {type(exc).__name__}: {exc}", flush=True)
                failed = True
                continue
            if dropped:
                print(
                    f"{kmax:>4} {dropped} of {args.repeat} repeats dropped; medians of the other "
                    f"{args.repeat - dropped}",
                    flush=True,
                )
            line = f"{kmax:>4} {medians(fl, 13)}"
            if modes:
                line += f" | {medians(sv[False], 16)} | {ratio(sv[False], fl):<16}"
            if True in sv:
                line += f" | {medians(sv[True], 14)} | {ratio(sv[True], sv[False])}"
            if "nojournal" in sv:
                line += f" | {medians(sv['nojournal'], 18)} | {ratio(sv[False], sv['nojournal'])}"
            print(line.rstrip(), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
