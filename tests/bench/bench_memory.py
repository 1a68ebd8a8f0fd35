"""Benchmark: does a learner's memory grow on one endless episode? RSS over 200,000 cliff steps.

Each learner runs in its own subprocess, closed loop on the cliff world (Cliff(h=10)) behind
an EnvCore with delay 5 (prefill hold), in one episode that never ends, and samples its own
resident set size (/proc/self/statm) every 20,000 steps. The learners are those a run
builds: a bank of one slave, interpreted (k = 5, as one slave process runs), a compiled
DSarsaBank of kmax 15 (the slave side of dSARSA(λ)X in one process) and MbsRmax (k = 5),
with the paper's cliff settings (5.2.1). The executed action is the most confident
proposal (the first on ties: no master RNG); the env's own per-step record of lags is
cleared, being no learner's.

Run: .venv/bin/python tests/bench/bench_memory.py [--steps N] [--every M]
Against an older checkout whose folders import at top level (slave.bank, common.messages),
whose single slave is slave.single.Slave:
     .venv/bin/python tests/bench/bench_memory.py --python OLD/.venv/bin/python --old OLD
Prints one RSS table (KiB per sample) and a verdict line per learner: the growth from the
first sample to the last. Not a test: tests/bench is not collected.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

LEARNERS = ("slave-k5", "bank-kmax15", "mbs-rmax-k5")
CLIFF = dict(alpha=0.3, gamma=0.2, lam=0.4, policy="softmax:0.2", rmax_k1=1, rmax_t=10)
DELAY = 5


def rss_kib() -> int:
    """This process's resident set size, from /proc/self/statm (in pages)."""
    with open("/proc/self/statm") as f:
        resident = int(f.read().split()[1])
    return resident * os.sysconf("SC_PAGE_SIZE") // 1024


def worker(learner: str, steps: int, every: int, old: str | None) -> list[tuple[int, int]]:
    """Run one learner for `steps` steps; return (step, RSS KiB) every `every` steps."""
    if old is not None:
        sys.path.insert(0, old)
    prefix = "" if old is not None else "dsarsa."
    imp = __import__("importlib").import_module
    messages, seeding = imp(prefix + "common.messages"), imp(prefix + "common.seeding")
    worlds, core = imp(prefix + "envsvc.worlds"), imp(prefix + "envsvc.core")
    delayline = imp(prefix + "envsvc.delayline")
    bank, mbs, policies = (imp(prefix + "slave." + m) for m in ("bank", "mbs", "policies"))
    gen, Feedback, Command = seeding.generator, messages.Feedback, messages.Command

    world = worlds.Cliff(h=10)
    S, A, seed = world.n_states, world.n_actions, 0
    env = core.EnvCore(world, delayline.DelaySchedule.parse(str(DELAY)), "hold", gen(seed, "world"), gen(seed, "delay"))
    opt = bank.LearnerOptions(
        alpha=CLIFF["alpha"], gamma=CLIFF["gamma"], lam=CLIFF["lam"], policy=policies.Policy.parse(CLIFF["policy"])
    )
    if learner == "slave-k5" and old is not None:
        agent = imp("slave.single").Slave(S, A, 5, opt, gen(seed, "slave", 5))
    elif learner == "slave-k5":
        agent = bank.DSarsaBank(S, A, [5], opt, [gen(seed, "slave", 5)], compiled=False)
    elif learner == "bank-kmax15":
        agent = bank.DSarsaBank(S, A, list(range(16)), opt, [gen(seed, "slave", k) for k in range(16)])
    else:
        agent = mbs.MbsRmax(
            S, A, 5, CLIFF["gamma"], CLIFF["rmax_t"], CLIFF["rmax_k1"], world.r_max, gen(seed, "slave", 5)
        )

    obs = env.reset(0)
    fb = Feedback(0, 0, messages.NO_ACTION, 0.0, obs.state)
    samples = []
    for n in range(steps):
        proposals = agent.observe(fb)
        a = max(proposals, key=lambda p: p.confidence).action
        obs = env.step(Command(0, n, a))
        env.lags.clear()
        fb = Feedback(0, n + 1, a, obs.reward, obs.state)
        if (n + 1) % every == 0:
            samples.append((n + 1, rss_kib()))
    return samples


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--every", type=int, default=20_000, help="sample RSS every this many steps")
    ap.add_argument("--python", default=sys.executable, help="interpreter for the learner processes")
    ap.add_argument(
        "--old",
        metavar="ROOT",
        default=None,
        help="an older checkout at ROOT, whose folders import at top level (slave.bank, not dsarsa.slave.bank)",
    )
    ap.add_argument("--learners", default=",".join(LEARNERS), help=f"comma-separated, of {', '.join(LEARNERS)}")
    ap.add_argument("--worker", choices=LEARNERS, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.steps < a.every or a.every < 1:
        ap.error(f"--steps must be >= --every >= 1, got --steps {a.steps} --every {a.every}")
    if a.worker:
        print(json.dumps(worker(a.worker, a.steps, a.every, a.old)))
        return
    learners = a.learners.split(",")
    for name in learners:
        if name not in LEARNERS:
            ap.error(f"--learners: {name!r} is not one of {', '.join(LEARNERS)}")
    results = {}
    for name in learners:
        cmd = [
            a.python,
            os.path.abspath(__file__),
            "--worker",
            name,
            "--steps",
            str(a.steps),
            "--every",
            str(a.every),
        ] + (["--old", a.old] if a.old else [])
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            sys.exit(f"{name} failed (exit {out.returncode}):\n{out.stderr}")
        results[name] = json.loads(out.stdout)
    code = f"old checkout {a.old}" if a.old else "this checkout"
    print(f"RSS (KiB) on the cliff (h=10, delay {DELAY}), one episode of {a.steps} steps; {code}; python {a.python}")
    print(f"{'step':>8} " + " ".join(f"{n:>14}" for n in learners))
    for i, (step, _) in enumerate(results[learners[0]]):
        print(f"{step:>8} " + " ".join(f"{results[n][i][1]:>14}" for n in learners))
    for name in learners:
        (s0, r0), (s1, r1) = results[name][0], results[name][-1]
        growth = r1 - r0
        print(
            f"{name}: {growth:+d} KiB from step {s0} to step {s1} "
            f"({growth * 1024 / (s1 - s0) if s1 > s0 else 0:.1f} bytes/step)"
        )


if __name__ == "__main__":
    main()
