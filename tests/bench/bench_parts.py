"""Benchmark: the µs per step of each part of the in-process path (deploy/compose.run_once).

Run: .venv/bin/python tests/bench/bench_parts.py [--steps N] [--repeats R]

Each part is timed where run_once calls it, with perf_counter around the call: the env
core (its own work: the Command's checks, the Observation), the delay line, the world,
the master's feedback (Alg. 2 line 9), the learner, the master's decision (lines 7-8, the
choice included), and the rest of the loop. The clock costs about 0.1 µs a call, which
lands in each timed part; the untimed whole run is printed beside the parts' sum.
Medians over the repeats.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict

from dsarsa.common.config import RunConfig
from dsarsa.common.seeding import run_seed
from dsarsa.common.wire import EpisodeStart
from dsarsa.deploy.compose import run_once
from dsarsa.envsvc.build import build_env, spaces_of
from dsarsa.master.build import build_loop, build_master
from dsarsa.master.loop import Finished
from dsarsa.slave.build import build_learner

CASES = {
    "dsarsa-x kmax=15": dict(world="wmaze", algo="dsarsa-x", kmax=15, delay="5"),
    "dsarsa-k k=5": dict(world="wmaze", algo="dsarsa-k", k=5, delay="5"),
    "mbs-rmax k=5": dict(world="wmaze", algo="mbs-rmax", k=5, delay="5"),
}
PARTS = ("env core", "delay line", "world", "master feedback", "learner", "master decide", "loop")


def timed(fn, totals, name):
    clock = time.perf_counter

    def call(*args):
        t = clock()
        out = fn(*args)
        totals[name] += clock() - t
        return out

    return call


def measure(cfg: RunConfig) -> tuple[dict[str, float], float, float]:
    """µs per step of each part, and of the instrumented and the plain whole run."""
    seed = run_seed(cfg.seed, 0)
    env = build_env(cfg, seed)
    learner = build_learner(cfg, spaces_of(env.world), seed)
    master = build_master(cfg, seed)
    loop = build_loop(cfg, master)
    totals: dict[str, float] = defaultdict(float)
    env.line = _Proxy(env.line, send=timed(env.line.send, totals, "delay line"))  # type: ignore[assignment]
    env.world = _Proxy(env.world, step=timed(env.world.step, totals, "world"))
    step = timed(env.step, totals, "env step")
    on_observation = timed(loop.on_observation, totals, "master feedback")
    on_proposals = timed(loop.on_proposals, totals, "master decide")
    observe = timed(learner.observe, totals, "learner")
    t0 = time.perf_counter()
    request = loop.start()
    while type(request) is not Finished:
        obs = env.reset(request.episode) if type(request) is EpisodeStart else step(request)
        request = on_proposals(observe(on_observation(obs)))
    whole = time.perf_counter() - t0
    steps = master.steps
    totals["env core"] = totals.pop("env step") - totals["delay line"] - totals["world"]
    totals["loop"] = whole - sum(totals[p] for p in PARTS if p != "loop")
    t0 = time.perf_counter()
    run_once(cfg, 0)
    plain = time.perf_counter() - t0
    return {p: totals[p] / steps * 1e6 for p in PARTS}, whole / steps * 1e6, plain / steps * 1e6


class _Proxy:
    """`obj` with some methods replaced (the timed ones); the rest passed through."""

    def __init__(self, obj, **methods):
        self._obj = obj
        self.__dict__.update(methods)

    def __getattr__(self, name):
        return getattr(self._obj, name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30000)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    print(f"in-process, wmaze, delay 5, {a.steps} steps, median of {a.repeats} (µs per step)")
    print(f"  {'part':16s} " + " ".join(f"{name:>17s}" for name in CASES))
    rows: dict[str, list[float]] = {}
    for kw in CASES.values():
        cfg = RunConfig(steps=a.steps, **kw).resolve()  # type: ignore[arg-type]
        run_once(cfg, 0)  # warm: the compiled kernel's load, the caches
        got = [measure(cfg) for _ in range(a.repeats)]
        for p in PARTS:
            rows.setdefault(p, []).append(statistics.median(g[0][p] for g in got))
        rows.setdefault("sum (timed run)", []).append(statistics.median(g[1] for g in got))
        rows.setdefault("run_once, untimed", []).append(statistics.median(g[2] for g in got))
    for p, vals in rows.items():
        print(f"  {p:16s} " + " ".join(f"{v:17.2f}" for v in vals))
    print(f"  {'steps/s (untimed)':16s} " + " ".join(f"{1e6 / v:17,.0f}" for v in rows["run_once, untimed"]))


if __name__ == "__main__":
    main()
