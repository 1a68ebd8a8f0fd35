"""Terminal output: a progress bar for long work, and the one-screen summary."""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence

import numpy as np


class Progress:
    """A one-line bar on a terminal (stderr); silent when stderr is not a terminal."""

    def __init__(self, total: int, label: str, stream=None, min_interval: float = 0.1):
        self.total, self.label = max(total, 1), label
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty()
        self.done = 0
        self.start = time.perf_counter()
        self._last = 0.0
        self.min_interval = min_interval

    def advance(self, n: int, note: str = "") -> None:
        self.done += n
        now = time.perf_counter()
        if self.enabled and (now - self._last >= self.min_interval or self.done >= self.total):
            self._last = now
            frac = min(self.done / self.total, 1.0)
            bar = "#" * int(30 * frac)
            rate = self.done / max(now - self.start, 1e-9)
            self.stream.write(f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}%  {rate:,.0f}/s {note}\x1b[K")
            self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def _ms(values) -> str:
    a = np.asarray(values, dtype=float)
    return f"{a.mean():.1f} ± {a.std():.1f}" if a.size else "-"


_SYMBOL = {"alpha": "α", "gamma": "γ", "lam": "λ", "policy": "policy", "kmax": "kmax"}


def summary(payload: dict, elapsed: float, defaulted: Sequence[str] = ()) -> str:
    """The one-screen summary of a results payload; `defaulted` names the meta-parameters
    the user left to the defaults (said when they are not the paper's)."""
    cfg, runs = payload["config"], payload["runs"]
    if not runs:
        return (
            f"dsarsa {cfg['algo']} on {cfg['world']}: no run finished"
            f" ({elapsed:.1f} s); a partial run, if any, is in the results file"
        )
    lines = [
        f"dsarsa {cfg['algo']} on {cfg['world']} (slip {cfg['slip']}), true delay {cfg['delay']}, "
        f"prefill {cfg['prefill']}, {len(runs)} run(s), seed {cfg['seed']}"
    ]
    learner = (
        f"γ={cfg['gamma']} policy={cfg['policy']}"
        if cfg["algo"] == "mbs-rmax"
        else f"α={cfg['alpha']} γ={cfg['gamma']} λ={cfg['lam']} policy={cfg['policy']}"
    )
    if cfg["algo"] == "dsarsa-x":
        learner += f" kmax={cfg['kmax']} confidence={cfg['confidence_scope']}"
    elif cfg["k"] is not None:
        learner += f" k={cfg['k']}"
    if cfg["algo"] == "mbs-rmax":
        learner += f" T={cfg['rmax_t']} K1={cfg['rmax_k1']}"
    lines.append("  " + learner)
    if cfg["world"].startswith("gym:"):

        def shown(n: str) -> str:
            if n == "budget":
                return f"{cfg['episodes']} episodes" if cfg["steps"] is None else f"{cfg['steps']} steps"
            return f"{_SYMBOL[n]}={cfg[n]}"

        if defaulted:
            lines.append(
                "  "
                + ", ".join(shown(n) for n in defaulted)
                + ": dsarsa's generic defaults for Gymnasium worlds, not the paper's"
            )
        if cfg["prefill"] == "random":
            lines.append("  prefill random: a Gymnasium env has no stay action (--prefill A for a fixed one)")
    steps = sum(sum(r["episode_lengths"]) for r in runs)
    if cfg["steps"] is None:
        first = [r["episode_lengths"][0] for r in runs if r["episode_lengths"]]
        last = [np.mean(r["episode_lengths"][-10:]) for r in runs if r["episode_lengths"]]
        lines.append(f"  episode length: first {_ms(first)}, mean of last 10 {_ms(last)}  (mean ± sd over runs)")
        rets = [np.mean(r["episode_returns"][-10:]) for r in runs if r["episode_returns"]]
        lines.append(f"  return, mean of last 10 episodes: {_ms(rets)}")
    else:
        tail = [np.mean(r["step_rewards"][-len(r["step_rewards"]) // 10 :]) for r in runs if r.get("step_rewards")]
        whole = [np.mean(r["step_rewards"]) for r in runs if r.get("step_rewards")]
        lines.append(f"  reward per step: whole run {_ms(whole)}, last 10% {_ms(tail)}")
    if cfg["algo"] == "dsarsa-x":
        pd = [np.asarray(r["predicted_delay"]) for r in runs]
        final = [int(p[-1]) for p in pd if p.size]
        vals, counts = np.unique(np.concatenate(pd) if pd else [], return_counts=True)
        mode = int(vals[counts.argmax()]) if vals.size else -1
        after = [float(np.mean(p[200:] == mode)) for p in pd if p.size > 200]
        lines.append(
            f"  predicted delay: final {final}; most chosen k = {mode}, "
            f"chosen on {100 * np.mean(after) if after else 0:.1f}% of steps after step 200"
        )
    lines.append(f"  {steps:,} steps in {elapsed:.1f} s ({steps / max(elapsed, 1e-9):,.0f} steps/s overall)")
    return "\n".join(lines)
