"""A compromised client, measured: each attack on a lock-step `dsarsa up`, several tries,
against an unattacked run of the same flags in the same series.

    python tests/bench/bench_attacks.py [--tries 5] [--steps 9000] [--runs 2] [--only NAME,...]

The run is `dsarsa up --world cliff --delay 3 --algo dsarsa-x --kmax 5 --steps STEPS
--runs RUNS` (secure unless the attack is on plain TCP). Each attack starts at the first
progress line past step 1,500 of run 0; the attacker is tests/test_attacks.py's, with the
run's own slave-1 bundle:

- flood: blocking puts on slave 1's proposal key for 5 s, as fast as it goes;
- sink 15: a subscription to the feedback with a 4-slot channel, never read, closed after 15 s;
- sink end: the same, held open until the run ends;
- flood + sink: the two in turn;
- tcp flood: the flood under --insecure (anyone may publish), against an unattacked
  insecure run;
- router stop: the router SIGSTOPped for 15 s, then SIGCONT.

The tries alternate the attacks' order. One row per attack: tries, status 0, runs equal
to `dsarsa run`'s (computed here), the median wall time and its ratio to the unattacked
median, the longest time between two steps of a try (the master's `longest_step_ms`,
median and range over the tries), router restarts the master asked for, and runs in which
a role lost its token.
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

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tests.test_attacks import ATTACKER  # noqa: E402
from tests.test_distributed import reference, standard  # noqa: E402

ATTACKS = {
    "none": ((), False),
    "flood": (("flood", "5"), False),
    "sink 15": (("sink", "15"), False),
    "sink end": (("sink", "end"), False),
    "flood + sink": (("flood", "5", "sink", "15"), False),
    "tcp none": ((), True),
    "tcp flood": (("flood", "5"), True),
    "router stop": ("stop", False),
}


def one(flags: list[str], plan, insecure: bool, tmp: Path, name: str) -> dict:
    out = tmp / f"{name}.json"
    argv = [sys.executable, "-m", "dsarsa.deploy.cli", "up", *flags, "--progress-every", "500", "--out", str(out)]
    argv += ["--insecure"] if insecure else []
    t0 = time.monotonic()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    assert proc.stdout is not None
    lines: list[str] = []
    attacker = None
    for line in proc.stdout:
        lines.append(line)
        if attacker is None and plan and line.strip().startswith("run 0 step ") and int(line.split()[3]) >= 1500:
            run_dir = out.with_suffix(".run")
            pids = json.loads((run_dir / "pids.json").read_text())
            if plan == "stop":
                os.kill(pids["router"], signal.SIGSTOP)
                time.sleep(15.0)
                try:
                    os.kill(pids["router"], signal.SIGCONT)
                except ProcessLookupError:
                    pass
                attacker = True
                continue
            head = next(ln for ln in lines if ln.startswith("dsarsa up: run ")).split()
            endpoint, run_id = head[5].rstrip(","), head[3].rstrip(",")
            bundle = "" if insecure else str(run_dir / "credentials" / "slave-1.json")
            log = open(tmp / f"{name}.attacker.log", "wb")
            attacker = subprocess.Popen(
                [sys.executable, "-c", ATTACKER, endpoint, run_id, bundle, str(pids["master"]), *plan],
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=ROOT,
            )
    rc = proc.wait()
    wall = time.monotonic() - t0
    if isinstance(attacker, subprocess.Popen):
        attacker.wait(120)
    data = json.loads(out.read_text()) if out.exists() else None
    events = data["distributed"]["events"] if data else []
    longest = [r.get("longest_step_ms") for r in data["runs"]] if data else []
    return {
        "rc": rc,
        "wall": wall,
        "longest": max((v for v in longest if isinstance(v, (int, float))), default=None),
        "runs": standard(data) if data else None,
        "restarts": sum("restart the router" in e for e in events),
        "lost": any("lost (token gone)" in e for e in events),
        "tail": "".join(lines[-5:]),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tries", type=int, default=5)
    p.add_argument("--steps", type=int, default=9000)
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--only", help="attacks to run, comma-separated (default: all; 'none' always)")
    args = p.parse_args()
    names = list(ATTACKS) if not args.only else ["none", *args.only.split(",")]
    if any(n.startswith("tcp") for n in names) and "tcp none" not in names:
        names.append("tcp none")
    flags = ["--world", "cliff", "--delay", "3", "--algo", "dsarsa-x", "--kmax", "5"]
    flags += ["--steps", str(args.steps), "--runs", str(args.runs)]
    ref = standard(reference(*flags))
    got: dict[str, list[dict]] = {n: [] for n in names}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.tries):
            order = names if i % 2 == 0 else list(reversed(names))
            for n in order:
                plan, insecure = ATTACKS[n]
                r = one(flags, plan, insecure, Path(tmp), f"{n.replace(' ', '_').replace('+', '')}_{i}")
                got[n].append(r)
                ok = r["rc"] == 0 and r["runs"] == ref
                gap = "?" if r["longest"] is None else f"{r['longest']:,.0f} ms"
                print(f"try {i} {n:<13} rc {r['rc']} equal {ok} wall {r['wall']:.1f} s longest step {gap}", flush=True)
                if r["rc"] != 0:
                    print(r["tail"], flush=True)
    base = {False: statistics.median(r["wall"] for r in got["none"])}
    if "tcp none" in got:
        base[True] = statistics.median(r["wall"] for r in got["tcp none"])
    print(f"\n{args.tries} tries each; flags: {' '.join(flags)}")
    print(
        f"{'attack':<13} {'rc 0':>5} {'equal':>6} {'wall s':>7} {'/none':>6} {'longest ms':>16} "
        f"{'restarts':>9} {'lost tokens':>12}"
    )
    for n, rs in got.items():
        wall = statistics.median(r["wall"] for r in rs)
        ok, equal = sum(r["rc"] == 0 for r in rs), sum(r["runs"] == ref for r in rs)
        restarted, lost = sum(r["restarts"] > 0 for r in rs), sum(r["lost"] for r in rs)
        ratio = wall / base[ATTACKS[n][1]]
        gaps = sorted(r["longest"] for r in rs if r["longest"] is not None)
        span = f"{statistics.median(gaps):,.0f} ({gaps[0]:,.0f}-{gaps[-1]:,.0f})" if gaps else "?"
        print(f"{n:<13} {ok:>5} {equal:>6} {wall:>7.1f} {ratio:>6.2f} {span:>16} {restarted:>9} {lost:>12}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
