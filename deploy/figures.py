"""`dsarsa figures`: regenerate the paper's Figures 1-14 and our ablations in one task pool.

One table (`FIGURES`) holds every experiment: the world, the curves with their settings
(only what differs from the paper's section-5 defaults, which `RunConfig.resolve` fills),
the budget and the plot. All curves of all selected figures are resolved, de-duplicated
(Figure 3's k=5 curve is Figure 2's) and run as one pool over `--jobs` processes. Then each
figure is drawn (PNG, matplotlib Agg) with its data beside it (CSV), the measured numbers
go to `summary.json`, and the side-by-side report is rendered from that summary.

This is a front end: it reads results and writes files; it changes no learning code, and
its only randomness is the configs' seeds (run r of every curve uses seed + r). A few
numbers the report's reasons need (confidence ties, where dSARSA(λ)k's steps go) are not
in a RunRecord, so `diagnostics` re-runs those configs with the same core objects and the
same seeds, watching each step; one of them is a labelled counterfactual learner.

Ctrl-C keeps what finished: the figures whose runs all completed are drawn, and
summary.json is written marked "incomplete" (exit 130, no report).
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from dsarsa.common.config import RunConfig
from dsarsa.common.errors import ConfigError, require
from dsarsa.deploy.report import Progress, write_json
from dsarsa.deploy.runcmd import execute, expected_steps
from dsarsa.common.compose import RunOutput, run_once

TRUE_DELAY = 5  # section 5: "the delay k was 5" in every experiment


@dataclass(frozen=True)
class Curve:
    """One line of a figure: a label (the paper's legend) and the settings that differ
    from the figure's world defaults."""

    label: str
    settings: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Figure:
    """One figure of the paper (or one ablation): what to run and how to draw it.

    kind: `episodes` (return per episode), `steps` (reward per step, smoothed),
    `delay` (predicted delay, mean ± sd every `every` steps), `drawing` (Figures 1, 8),
    `switch` (the delay-change ablation).
    """

    key: str
    title: str
    world: str
    kind: str
    curves: tuple[Curve, ...] = ()
    every: int = 5             # delay plots: one point every `every` steps
    horizon: int = 200         # delay plots: steps shown
    smooth: int = 50           # step plots: moving-average window (steps)
    ylim: tuple[float, float] | None = None
    max_steps: int | None = None   # per-figure episode cap (None: the config's 10000)
    note: str = ""

    @property
    def number(self) -> str:
        return self.key[3:] if self.key.startswith("fig") else self.key


def _comparison(noisy: bool, cliff: bool) -> tuple[Curve, ...]:
    """Figures 2, 5, 9, 12: the reference, the baselines (with their extra α) and ours."""
    if cliff:
        extra = 0.005 if noisy else 0.03        # 5.2.1 / 5.2.2: "also ... α = 0.03 / 0.005"
        main = 0.05 if noisy else 0.3
    else:
        extra = 0.01 if noisy else 0.1          # 5.1.1 / 5.1.2: "also ... α = 0.1 / 0.01"
        main = 0.1 if noisy else 1.0
    kmax = 5 if (noisy and not cliff) else 15   # 5.1.2: "kmax = 5 for dSARSA(λ)X"
    return (
        Curve("Sarsa(λ) with no delay", {"algo": "sarsa", "delay": "0"}),
        Curve("Sarsa(λ)", {"algo": "sarsa"}),
        Curve(f"dSARSA(λ) (α={main:g})", {"algo": "dsarsa", "alpha": main}),
        Curve(f"dSARSA(λ) (α={extra:g})", {"algo": "dsarsa", "alpha": extra}),
        Curve("MBS+R-max", {"algo": "mbs-rmax"}),
        Curve("dSARSA(λ)k (k=5)", {"algo": "dsarsa-k", "k": 5}),
        Curve(f"dSARSA(λ)X (kmax={kmax})", {"algo": "dsarsa-x", "kmax": kmax}),
    )


def _wrong_k() -> tuple[Curve, ...]:
    """Figures 3, 6, 10, 13: dSARSA(λ)k told k = 4, 5 (true) and 6."""
    return tuple(Curve(f"dSARSA(λ)k (k={k})", {"algo": "dsarsa-k", "k": k}) for k in (4, 5, 6))


def _kmax() -> tuple[Curve, ...]:
    """Figures 4, 7, 11, 14: dSARSA(λ)X with kmax 5, 10, 15."""
    return tuple(Curve(f"dSARSA(λ)X (kmax={m})", {"algo": "dsarsa-x", "kmax": m}) for m in (5, 10, 15))


def _figure_table() -> tuple[Figure, ...]:
    figs = [
        Figure("fig1", "Figure 1: the W-maze (our reconstruction)", "wmaze", "drawing"),
        Figure("fig8", "Figure 8: the cliff edge problem (h = 10)", "cliff", "drawing"),
    ]
    for noisy, (a, b, c) in ((False, (2, 3, 4)), (True, (5, 6, 7))):
        w = "wmaze-noisy" if noisy else "wmaze"
        name = "noisy W-maze" if noisy else "W-maze"
        figs += [
            Figure(f"fig{a}", f"Figure {a}: comparison on the {name}", w, "episodes",
                   _comparison(noisy, cliff=False), ylim=(-300 if noisy else -200, 0)),
            Figure(f"fig{b}", f"Figure {b}: dSARSA(λ)k with true and wrong k on the {name}", w,
                   "episodes", _wrong_k(), ylim=(-300 if noisy else -200, 0)),
            Figure(f"fig{c}", f"Figure {c}: predicted delay of dSARSA(λ)X on the {name}", w,
                   "delay", _kmax(), every=10 if noisy else 5, horizon=600 if noisy else 150),
        ]
    for noisy, (a, b, c) in ((False, (9, 10, 11)), (True, (12, 13, 14))):
        w = "cliff-noisy" if noisy else "cliff"
        name = "noisy cliff edge" if noisy else "cliff edge"
        figs += [
            Figure(f"fig{a}", f"Figure {a}: comparison on the {name}", w, "steps",
                   _comparison(noisy, cliff=True)),
            Figure(f"fig{b}", f"Figure {b}: dSARSA(λ)k with true and wrong k on the {name}", w,
                   "steps", _wrong_k()),
            Figure(f"fig{c}", f"Figure {c}: predicted delay of dSARSA(λ)X on the {name}", w,
                   "delay", _kmax(), every=5, horizon=300),
        ]
    x = {"algo": "dsarsa-x"}
    figs += [
        Figure("scope", "Ablation: confidence scope, episode (paper) vs run", "wmaze", "episodes", (
            Curve("W-maze, scope episode", {**x, "confidence_scope": "episode"}),
            Curve("W-maze, scope run", {**x, "confidence_scope": "run"}),
            Curve("noisy W-maze, scope episode", {**x, "world": "wmaze-noisy", "confidence_scope": "episode"}),
            Curve("noisy W-maze, scope run", {**x, "world": "wmaze-noisy", "confidence_scope": "run"}),
        ), ylim=(-300, 0)),
        Figure("early", "Ablation: --early-predict off (paper) vs on", "wmaze", "episodes", (
            Curve("dSARSA(λ)k, wait until n ≥ k+2", {"algo": "dsarsa-k"}),
            Curve("dSARSA(λ)k, early predict", {"algo": "dsarsa-k", "early_predict": True}),
            Curve("dSARSA(λ)X, wait until n ≥ k+2", x),
            Curve("dSARSA(λ)X, early predict", {**x, "early_predict": True}),
            Curve("noisy W-maze, dSARSA(λ)k, wait until n ≥ k+2", {"algo": "dsarsa-k", "world": "wmaze-noisy"}),
            Curve("noisy W-maze, dSARSA(λ)k, early predict",
                  {"algo": "dsarsa-k", "world": "wmaze-noisy", "early_predict": True}),
        ), ylim=(-200, 0)),
        Figure("prefill", "Ablation: prefill hold (ours) vs random", "wmaze", "episodes", (
            Curve("dSARSA(λ)k, hold", {"algo": "dsarsa-k"}),
            Curve("dSARSA(λ)k, random", {"algo": "dsarsa-k", "prefill": "random"}),
            Curve("dSARSA(λ)X, hold", x),
            Curve("dSARSA(λ)X, random", {**x, "prefill": "random"}),
        ), ylim=(-200, 0)),
        Figure("switch", "Ablation: delay 5 → 2 mid-run, confidence window W", "cliff", "switch",
               tuple(Curve(f"{name}, W={w}" + ("" if w else " (all, the paper)"),
                           {**x, "world": world, "confidence_window": w})
                     for world, name in (("cliff", "cliff"), ("cliff-noisy", "noisy cliff"))
                     for w in (0, 50, 200)),
               smooth=50, note="each curve also runs with a constant delay 5, for the cost"),
    ]
    return tuple(figs)


FIGURES = _figure_table()
BY_KEY = {f.key: f for f in FIGURES}


# -- budgets and configs -----------------------------------------------------------------

@dataclass(frozen=True)
class Budget:
    """The user's scale: runs, seed, and optional overrides of the paper's budgets."""

    runs: int = 10
    seed: int = 0
    episodes: int | None = None      # maze episodes per run (paper: 100)
    steps: int | None = None         # cliff steps per run (paper: 3000)
    max_steps: int | None = None     # cap on a maze episode (default: 10000, or the figure's)


def switch_step(steps: int) -> int:
    """The delay-change ablation switches at half the run (1500 of the paper's 3000)."""
    return steps // 2


def curve_config(fig: Figure, curve: Curve, budget: Budget, delay: str | None = None) -> RunConfig:
    """The resolved config of one curve under a budget."""
    s = dict(curve.settings)
    world = s.pop("world", fig.world)
    cfg = RunConfig(world=world, runs=budget.runs, seed=budget.seed, **s)
    if delay is not None:
        cfg = replace(cfg, delay=delay)
    if cfg.family == "maze":
        cap = budget.max_steps if budget.max_steps is not None else fig.max_steps
        cfg = replace(cfg, episodes=budget.episodes, max_steps=cap)
    else:
        cfg = replace(cfg, steps=budget.steps)
    return cfg.resolve()


def figure_configs(fig: Figure, budget: Budget) -> dict[str, RunConfig]:
    """label -> resolved config for every run a figure needs."""
    out = {c.label: curve_config(fig, c, budget) for c in fig.curves}
    if fig.kind == "switch":
        base = curve_config(fig, fig.curves[0], budget)
        at = switch_step(base.steps)
        for c in fig.curves:
            out[f"{c.label} | switch"] = curve_config(fig, c, budget, delay=f"{TRUE_DELAY}@0,2@{at}")
    return out


def _cost(cfg: RunConfig) -> float:
    """A rough cost, to start the long runs first so both cores stay busy to the end."""
    width = (cfg.kmax + 1) / 3 if cfg.algo == "dsarsa-x" else 1.0
    if cfg.family == "cliff":
        return cfg.steps * width / 3000
    k_true = int(cfg.delay.split("@")[0].split(",")[0])
    wrong = cfg.algo == "dsarsa-k" and cfg.k != k_true
    slow = wrong or cfg.algo in ("sarsa", "dsarsa") and k_true > 0
    return cfg.episodes * width * (30.0 if wrong and cfg.slip == 0 else 5.0 if slow else 1.0) / 100


# -- per-run numbers -----------------------------------------------------------------------

def _matrix(rows: Sequence[Sequence[float]], length: int | None = None) -> np.ndarray:
    """Runs x items, padded with NaN where a run is shorter."""
    n = length if length is not None else max((len(r) for r in rows), default=0)
    m = np.full((len(rows), n), np.nan)
    for i, r in enumerate(rows):
        r = list(r)[:n]
        m[i, :len(r)] = r
    return m


def _stats(values) -> dict:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if not a.size:
        return {"mean": None, "sd": None, "n": 0}
    return {"mean": float(a.mean()), "sd": float(a.std(ddof=1)) if a.size > 1 else 0.0,
            "n": int(a.size), "min": float(a.min()), "max": float(a.max())}


def _warmup_mask(lengths: Sequence[int], warmup: int) -> np.ndarray:
    """True at the steps whose index inside their episode is >= warmup."""
    return np.concatenate([np.arange(n) >= warmup for n in lengths]) if lengths else np.zeros(0, bool)


def settle_step(pred: Sequence[int], lengths: Sequence[int], true_k: int, limit: int) -> int | None:
    """The first global step g from which the chosen k equals true_k on every step up to
    `limit`, leaving out each episode's first true_k + 2 steps (Algorithm 1 line 10: the
    true slave makes no prediction before n = k + 2, and its confidence is reset each
    episode under the paper's scope). None if it is still wrong at step limit - 1."""
    p = np.asarray(pred[:limit])
    ok = (p == true_k) | ~_warmup_mask(lengths, true_k + 2)[:p.size]
    bad = np.flatnonzero(~ok)
    if not bad.size:
        return 0
    g = int(bad[-1]) + 1
    return g if g < p.size else None


def curve_metrics(cfg: RunConfig, outs: Sequence[RunOutput]) -> dict:
    recs = [o.record for o in outs]
    m: dict = {"runs": len(recs), "total_steps": int(sum(sum(r.episode_lengths) for r in recs))}
    if cfg.steps is None:
        ret = _matrix([r.episode_returns for r in recs])
        length = _matrix([r.episode_lengths for r in recs])
        m["first_episode_steps"] = _stats(length[:, 0])
        m["return_last10"] = _stats(np.nanmean(ret[:, -10:], axis=1))
        m["return_all"] = _stats(np.nanmean(ret, axis=1))
        m["truncated_episodes"] = int(np.sum(length >= (cfg.max_steps or np.inf)))
        m["max_steps"] = cfg.max_steps
    else:
        rew = _matrix([r.step_rewards for r in recs])
        tail = max(rew.shape[1] // 10, 1)
        m["reward_all"] = _stats(np.nanmean(rew, axis=1))
        m["reward_last10pct"] = _stats(np.nanmean(rew[:, -tail:], axis=1))
        m["reward_first10pct"] = _stats(np.nanmean(rew[:, :tail], axis=1))
    if cfg.algo == "dsarsa-x":
        hits, settles, in_first, in_three, ep1 = [], [], [], [], []
        for r in recs:
            p = np.asarray(r.predicted_delay)
            keep = _warmup_mask(r.episode_lengths, TRUE_DELAY + 2)[:p.size]
            hits.append(float(np.mean(p[keep] == TRUE_DELAY)) if keep.any() else np.nan)
            ends = np.cumsum(r.episode_lengths)
            limit = int(ends[min(9, len(ends) - 1)]) if cfg.steps is None else p.size
            g = settle_step(p, r.episode_lengths, TRUE_DELAY, limit)
            settles.append(np.nan if g is None else g)
            if cfg.steps is None:
                g1 = settle_step(p, r.episode_lengths, TRUE_DELAY, int(ends[0]))
                ep1.append(np.nan if g1 is None else g1)
            if cfg.steps is None and g is not None:
                in_first.append(g < ends[0])
                in_three.append(g < ends[min(2, len(ends) - 1)])
            elif cfg.steps is None:
                in_first.append(False)
                in_three.append(False)
        m["true_k_share"] = _stats(hits)
        m["settle_step"] = _stats(settles)
        m["settle_unsettled_runs"] = int(np.sum(~np.isfinite(np.asarray(settles, float))))
        m["settle_limit"] = "end of episode 10" if cfg.steps is None else "end of the run"
        if cfg.steps is None:
            m["settle_step_within_episode1"] = _stats(ep1)
            m["settled_within_episode1_runs"] = int(np.sum(np.isfinite(np.asarray(ep1, float))))
            m["settled_in_first_episode"] = int(sum(in_first))
            m["settled_in_first_three_episodes"] = int(sum(in_three))
    return m


def mean_curve_settle(outs: Sequence[RunOutput], every: int, horizon: int,
                      tol: float = 0.5) -> int | None:
    """The Figure-4 reading: the first plotted step (every `every` steps) from which the
    mean predicted delay over runs stays within `tol` of the true delay up to `horizon`."""
    m = _matrix([o.record.predicted_delay for o in outs], horizon)
    idx = np.arange(0, m.shape[1], every)
    mean = np.nanmean(m[:, idx], axis=0)
    bad = np.flatnonzero(~(np.abs(mean - TRUE_DELAY) <= tol))
    if not bad.size:
        return 0
    j = int(bad[-1]) + 1
    return int(idx[j]) if j < idx.size else None


def switch_metrics(outs_switch: Sequence[RunOutput], outs_const: Sequence[RunOutput],
                   at: int) -> dict:
    """Steps after the change until the chosen k is 2 for good; the cost with constant delay."""
    delays, rewards_after, share_after = [], [], []
    for o in outs_switch:
        p = np.asarray(o.record.predicted_delay)
        after = p[at:]
        share_after.append(float(np.mean(after == 2)) if after.size else np.nan)
        bad = np.flatnonzero(after != 2)
        g = 0 if not bad.size else int(bad[-1]) + 1
        delays.append(np.nan if g >= after.size else g)
        rewards_after.append(float(np.mean(o.record.step_rewards[at:])) if after.size else np.nan)
    const_share, const_reward = [], []
    for o in outs_const:
        p = np.asarray(o.record.predicted_delay)
        const_share.append(float(np.mean(p[TRUE_DELAY + 2:] == TRUE_DELAY)))
        const_reward.append(float(np.mean(o.record.step_rewards)))
    return {"switch_at": at,
            "steps_to_switch": _stats(delays),
            "never_switched_runs": int(np.sum(~np.isfinite(np.asarray(delays, float)))),
            "share_k2_after_switch": _stats(share_after),
            "reward_after_switch": _stats(rewards_after),
            "constant_share_true_k": _stats(const_share),
            "constant_reward": _stats(const_reward)}


# -- diagnostics: instrumented re-runs with the core objects ----------------------------------
#
# The engine's RunRecord has no per-step confidences and no start states, so the two
# numbers below re-run a few configs in this process with the same objects the engine
# drives (make_env, make_learner, MasterCore) and watch each step. Same seeds, same
# results: the plain variant reproduces the engine's returns exactly.

def _diagnostic_loop(cfg: RunConfig, run: int, learner=None, on_step=None):
    """One run of cfg like `run_once`, calling on_step(fb, proposals, chosen_k, learner)
    after each decision; returns (record, start state of each episode, world)."""
    from dsarsa.common.seeding import generator, run_seed
    from dsarsa.master.core import MasterCore
    from dsarsa.common.compose import build_env as make_env
    from dsarsa.common.compose import build_learner as make_learner
    seed = run_seed(cfg.seed, run)
    env = make_env(cfg, seed)
    learner = learner(cfg, env.world, seed) if learner else make_learner(cfg, env.world, seed)
    master = MasterCore(seed, generator(seed, "master"))
    starts = []
    for episode in range(cfg.episodes):
        obs = env.reset(episode)
        starts.append(obs.state)
        while True:
            fb = master.feedback(obs)                                   # Alg. 2 line 9
            proposals = learner.observe(fb)                             # line 7
            if fb.last:
                break
            command = master.decide(fb.episode, fb.step, proposals)    # line 8
            if on_step is not None:
                on_step(fb, proposals, master.record.predicted_delay[-1])
            obs = env.step(command)
    return master.record, starts, env.world


def tie_share(cfg: RunConfig, runs: int, early: int = 10) -> dict:
    """dsarsa-x: of the choices after warm-up (n >= k+2 for the true k) that are not slave
    TRUE_DELAY, the share where the chosen slave's confidence equals slave TRUE_DELAY's
    exactly (a tie the master broke at random, Algorithm 2 line 8); over all episodes and
    over the first `early` episodes."""
    count = {"all": [0, 0], "early": [0, 0]}       # [wrong choices, ties]

    def watch(fb, proposals, chosen):
        if fb.step < TRUE_DELAY + 2 or chosen == TRUE_DELAY:
            return
        conf = {p.k: p.confidence for p in proposals}
        tie = int(conf[chosen] == conf[TRUE_DELAY])
        for scope in ("all", "early") if fb.episode < early else ("all",):
            count[scope][0] += 1
            count[scope][1] += tie

    for r in range(runs):
        _diagnostic_loop(cfg, r, on_step=watch)
    return {"early_episodes": early, **{
        f"{scope}_{name}": v for scope, (w, t) in count.items()
        for name, v in (("wrong_choices", w), ("ties", t), ("tie_share", t / w if w else None))}}


def _greedy_bootstrap_bank():
    """A counterfactual dSARSA(λ)k (diagnostic only, not an algorithm of the paper): in the
    Sarsa updates whose bootstrapped action a_{n-k-1} was chosen in the warm-up (its step
    n-k-1 < k+2, so chosen on Q(s_n), Algorithm 1 line 25, not for the state it met), the
    target uses max_a Q(s_{n-1}, a) instead. Memorize still sees the executed action."""
    from dsarsa.slave.bank import DSarsaBank

    class GreedyBootstrapBank(DSarsaBank):
        def _learn(self, n: int) -> None:
            k = self.ks[0]
            if not (k + 2 <= n < 2 * k + 3):
                return super()._learn(n)
            s1, c = self._states[n - 1], int(self._acts[n - k - 1])
            held, best = self.Q[0, s1, c], self.Q[0, s1].max()
            self.Q[0, s1, c] = best                      # line 18 reads Q(s_{n-1}, a_{n-k-1})
            super()._learn(n)
            self.Q[0, s1, c] += held - best              # keep the update's own change
    return GreedyBootstrapBank


def warmup_diagnostic(cfg: RunConfig, runs: int) -> dict:
    """dsarsa-k on a maze: where do the steps go? For the paper's rule, the greedy-bootstrap
    counterfactual and --early-predict: returns, the last 10 episodes' excess steps over the hold
    optimum (k held steps + shortest path from s_0), and their long tail."""
    from dsarsa.common.seeding import generator
    from dsarsa.common.compose import learner_options
    k = cfg.k
    out: dict = {"k": k, "runs": runs}
    variants = (("paper", cfg, None), ("greedy_bootstrap", cfg, _greedy_bootstrap_bank()),
                ("early_predict", replace(cfg, early_predict=True), None))
    for name, vcfg, bank in variants:
        make = None if bank is None else (
            lambda c, world, seed, cls=bank: cls(world.n_states, world.n_actions, c.slave_ks,
                                                 learner_options(c),
                                                 [generator(seed, "slave", s) for s in c.slave_ks]))
        rets, last10, excess, longest = [], [], [], []
        for r in range(runs):
            rec, starts, world = _diagnostic_loop(vcfg, r, learner=make)
            dist = world.distances()
            n_ep = len(rec.episode_lengths)
            rets.append(float(np.mean(rec.episode_returns)))
            last10.append(float(np.mean(rec.episode_returns[-10:])))
            ex = [rec.episode_lengths[e] - k - int(dist[starts[e]]) for e in range(max(0, n_ep - 10), n_ep)]
            excess += ex
            longest.append(max(rec.episode_lengths[-10:]))
        long_at = 4 * (k + int(world.distances()[list(world.starts)].max()))
        ex = np.asarray(excess, float)
        out[name] = {"return_all": _stats(rets), "return_last10": _stats(last10),
                     "excess_last10_median": float(np.median(ex)), "excess_last10_mean": float(ex.mean()),
                     "excess_last10_zero_share": float(np.mean(ex == 0)),
                     "longest_last10": int(max(longest)), "long_at": long_at,
                     "runs_with_long_last10": int(sum(x >= long_at for x in longest))}
    return out


def diagnostic_tasks(per_fig: dict[str, dict[str, RunConfig]], runs: int) -> list[tuple]:
    """(summary key, curve label or None, function, config, runs) for the selected figures."""
    tasks: list[tuple] = []
    if "fig2" in per_fig:
        tasks.append(("warmup_wmaze", None, warmup_diagnostic, per_fig["fig2"]["dSARSA(λ)k (k=5)"], runs))
    for key in ("fig4", "fig7"):
        for label, cfg in per_fig.get(key, {}).items():
            tasks.append((f"ties_{key}", label, tie_share, cfg, runs))
    return tasks


def diagnostics(tasks: Sequence[tuple], jobs: int) -> dict:
    """Run the diagnostic tasks on `jobs` processes; {key: result} or {key: {label: result}}."""
    out: dict = {}
    if not tasks:
        return out
    if jobs <= 1:
        results = [fn(cfg, runs) for _, _, fn, cfg, runs in tasks]
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(fn, cfg, runs) for _, _, fn, cfg, runs in tasks]
            try:
                results = [f.result() for f in futures]
            except KeyboardInterrupt:
                for f in futures:
                    f.cancel()
                raise
    for (key, label, *_), res in zip(tasks, results):
        if label is None:
            out[key] = res
        else:
            out.setdefault(key, {})[label] = res
    return out


# -- drawing -------------------------------------------------------------------------------

def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _band(ax, x, m: np.ndarray, label: str, color=None):
    """The mean over runs as a line, the 25-75 percentile band over runs shaded."""
    mean = np.nanmean(m, axis=0)
    q25, q75 = np.nanpercentile(m, 25, axis=0), np.nanpercentile(m, 75, axis=0)
    line, = ax.plot(x, mean, label=label, lw=1.6, color=color)
    ax.fill_between(x, q25, q75, color=line.get_color(), alpha=0.15, lw=0)
    return mean, q25, q75


def _moving(m: np.ndarray, w: int) -> np.ndarray:
    """Trailing moving average along each row (window w, shorter at the start)."""
    w = max(1, min(w, m.shape[1]))
    c = np.cumsum(np.nan_to_num(m), axis=1)
    c = np.concatenate([np.zeros((m.shape[0], 1)), c], axis=1)
    idx = np.arange(1, m.shape[1] + 1)
    lo = np.maximum(idx - w, 0)
    return (c[:, idx] - c[:, lo]) / (idx - lo)


def _write_csv(path: Path, header: Sequence[str], rows) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    os.replace(tmp, path)


def _finish(fig, ax, path: Path, title: str, legend_loc="lower right") -> None:
    ax.set_title(title, fontsize=11)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), framealpha=0.9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)


def draw_curves(fig_spec: Figure, data: dict[str, list[RunOutput]], out: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10.5, 5))
    rows = []
    episodic = fig_spec.kind == "episodes"
    for label, outs in data.items():
        if episodic:
            m = _matrix([o.record.episode_returns for o in outs])
            x = np.arange(1, m.shape[1] + 1)
        else:
            m = _moving(_matrix([o.record.step_rewards for o in outs]), fig_spec.smooth)
            x = np.arange(1, m.shape[1] + 1)
        shown = label
        if episodic and fig_spec.ylim and np.nanmean(m) < fig_spec.ylim[0]:
            shown = f"{label}: below the axis, mean {np.nanmean(m):.0f}"
        mean, q25, q75 = _band(ax, x, m, shown)
        sd = np.nanstd(m, axis=0, ddof=1) if m.shape[0] > 1 else np.zeros_like(mean)
        lo, hi = np.nanmin(m, axis=0), np.nanmax(m, axis=0)
        rows += [(label, int(xi), *(f"{v:.4f}" for v in vals), m.shape[0])
                 for xi, *vals in zip(x, mean, sd, q25, q75, lo, hi)]
    if episodic:
        ax.set_xlabel("Number of episodes")
        ax.set_ylabel("Average reward (return of the episode)")
        if fig_spec.ylim:
            ax.set_ylim(*fig_spec.ylim)
            ax.text(1.01, 0.0, f"y clipped at {fig_spec.ylim[0]:g};\nfull data in the CSV",
                    transform=ax.transAxes, fontsize=8, color="0.3", va="bottom")
        loc = "lower right"
    else:
        ax.set_xlabel("Number of steps")
        ax.set_ylabel(f"Average reward per step (moving mean over {fig_spec.smooth} steps)")
        loc = "lower right"
    runs = next(iter(data.values())) if data else []
    _finish(fig, ax, out / f"{fig_spec.key}.png",
            f"{fig_spec.title}\n(line: mean over {len(runs)} runs; band: 25-75 percentile over runs)", loc)
    _write_csv(out / f"{fig_spec.key}.csv",
               ("curve", "episode" if episodic else "step", "mean", "sd", "q25", "q75", "min", "max",
                "runs"), rows)


def draw_delay(fig_spec: Figure, data: dict[str, list[RunOutput]], out: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10.5, 5))
    rows = []
    h, every = fig_spec.horizon, fig_spec.every
    for i, (label, outs) in enumerate(data.items()):
        m = _matrix([o.record.predicted_delay for o in outs], h)
        idx = np.arange(0, m.shape[1], every)
        mean = np.nanmean(m[:, idx], axis=0)
        sd = np.nanstd(m[:, idx], axis=0, ddof=1) if m.shape[0] > 1 else np.zeros_like(mean)
        shift = (i - 1) * every * 0.15           # keep the error bars of the curves apart
        ax.errorbar(idx + shift, mean, yerr=sd, label=label, capsize=2, lw=1.2, marker="o", ms=3)
        rows += [(label, int(x), f"{a:.4f}", f"{b:.4f}", m.shape[0]) for x, a, b in zip(idx, mean, sd)]
        if outs[0].record.episode_lengths and fig_spec.world.startswith("wmaze"):
            first = np.mean([o.record.episode_lengths[0] for o in outs])
            ax.axvline(first, ls=":", lw=1, color=ax.lines[-1].get_color())
    ax.axhline(TRUE_DELAY, ls="--", color="0.3", lw=1, label=f"true delay k = {TRUE_DELAY}")
    ax.set_xlabel("Number of steps (over episodes)")
    ax.set_ylabel("Predicted delay (k of the chosen slave)")
    ax.set_xlim(-every, h)
    extra = "; dotted: mean end of episode 1" if fig_spec.world.startswith("wmaze") else ""
    runs = len(next(iter(data.values())))
    _finish(fig, ax, out / f"{fig_spec.key}.png",
            f"{fig_spec.title}\n(mean ± sd over {runs} runs, every {every} steps{extra})", "upper right")
    _write_csv(out / f"{fig_spec.key}.csv", ("curve", "step", "mean", "sd", "runs"), rows)


def draw_switch(fig_spec: Figure, data: dict[str, list[RunOutput]], at: int, out: Path) -> None:
    plt = _plt()
    worlds = list(dict.fromkeys(c.settings.get("world", fig_spec.world) for c in fig_spec.curves))
    fig, axes = plt.subplots(2, len(worlds), figsize=(6.5 * len(worlds), 7), sharex=True, squeeze=False)
    rows = []
    runs = 0
    for c in fig_spec.curves:
        col = worlds.index(c.settings.get("world", fig_spec.world))
        ax1, ax2 = axes[0, col], axes[1, col]
        outs = data[f"{c.label} | switch"]
        runs = len(outs)
        pd = _moving(_matrix([o.record.predicted_delay for o in outs]).astype(float), fig_spec.smooth)
        rw = _moving(_matrix([o.record.step_rewards for o in outs]), fig_spec.smooth)
        x = np.arange(1, pd.shape[1] + 1)
        m1, *_ = _band(ax1, x, pd, c.label)
        m2, *_ = _band(ax2, x, rw, c.label)
        rows += [(c.label, int(xi), f"{a:.4f}", f"{b:.4f}", pd.shape[0]) for xi, a, b in zip(x, m1, m2)]
        ax1.set_title(worlds[col], fontsize=10)
    for col in range(len(worlds)):
        for ax in axes[:, col]:
            ax.axvline(at, ls=":", color="0.3", lw=1)
            ax.grid(alpha=0.3)
        axes[0, col].set_ylabel(f"Predicted delay\n(moving mean, {fig_spec.smooth} steps)")
        axes[1, col].set_ylabel(f"Reward per step\n(moving mean, {fig_spec.smooth} steps)")
        axes[1, col].set_xlabel(f"Number of steps (true delay 5, then 2 from step {at})")
        axes[0, col].legend(fontsize=8, loc="center left")
    fig.suptitle(f"{fig_spec.title}\n(line: mean over {runs} runs; band: 25-75 percentile over runs)",
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(out / f"{fig_spec.key}.png", dpi=110)
    plt.close(fig)
    _write_csv(out / f"{fig_spec.key}.csv",
               ("curve", "step", "predicted_delay_mean", "reward_mean", "runs"), rows)


def draw_world(fig_spec: Figure, out: Path, h: int) -> dict:
    """Figures 1 and 8 from our own world objects, with the layout as CSV."""
    from dsarsa.common.compose import wmaze
    from dsarsa.envsvc.worlds import Cliff
    plt = _plt()
    if fig_spec.world == "wmaze":
        maze = wmaze()
        dist = maze.distances()
        n_rows, n_cols = len(maze.rows), len(maze.rows[0])
        fig, ax = plt.subplots(figsize=(1.1 * n_cols + 1, 1.1 * n_rows + 1))
        index = {cell: i for i, cell in enumerate(maze.cells)}
        rows = []
        for r in range(n_rows):
            for c in range(n_cols):
                ch = maze.rows[r][c]
                s = index.get((r, c))
                face = "black" if ch == "#" else ("#9fd39f" if s in maze.goals else "white")
                ax.add_patch(plt.Rectangle((c, n_rows - 1 - r), 1, 1, facecolor=face, edgecolor="0.5"))
                if s is not None:
                    txt = "GOAL" if s in maze.goals else f"s{s}\n{dist[s]}"
                    ax.text(c + 0.5, n_rows - 0.5 - r, txt, ha="center", va="center", fontsize=9)
                rows.append((r, c, ch, "" if s is None else s, "" if s is None else int(dist[s])))
        ax.set_xlim(0, n_cols)
        ax.set_ylim(0, n_rows)
        ax.set_aspect("equal")
        ax.axis("off")
        ax.set_title("Figure 1: W-maze (our reconstruction)\n"
                     "cell: state, shortest steps to GOAL; start uniform over free cells", fontsize=9)
        fig.tight_layout()
        fig.savefig(out / "fig1.png", dpi=110)
        plt.close(fig)
        _write_csv(out / "fig1.csv", ("row", "col", "cell", "state", "steps_to_goal"), rows)
        starts = [s for s in maze.starts]
        return {"cells": maze.n_states, "rows": n_rows, "cols": n_cols,
                "mean_steps_to_goal": float(np.mean(dist[starts])),
                "max_steps_to_goal": int(dist[starts].max())}
    cliff = Cliff(h=h)
    fig, ax = plt.subplots(figsize=(1.0 * h + 1, 2.4))
    rows = []
    for i in range(h):
        ax.add_patch(plt.Rectangle((i, 0), 1, 1, facecolor="#dde8f7" if i else "#f7e3c4", edgecolor="0.4"))
        ax.text(i + 0.5, 0.62, f"s{i + 1}", ha="center", fontsize=10)
        ax.text(i + 0.5, 0.25, f"+{cliff.reward(i, 1, i):g}", ha="center", fontsize=9, color="0.25")
        rows.append((i + 1, cliff.reward(i, 1, i), "start" if i == 0 else ""))
    ax.annotate("", xy=(0.5, 1.05), xytext=(h - 0.5, 1.05),
                arrowprops=dict(arrowstyle="->", connectionstyle="arc3,rad=0.12", color="firebrick"))
    ax.text(h / 2, 1.25, f"RIGHT at s{h}: fall, back to s1", ha="center", color="firebrick", fontsize=9)
    ax.set_xlim(-0.2, h + 0.2)
    ax.set_ylim(-0.2, 2.4)
    ax.axis("off")
    ax.set_title(f"Figure 8: cliff edge, h = {h} (actions LEFT, STAY, RIGHT; reward +i in s_i)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "fig8.png", dpi=110)
    plt.close(fig)
    _write_csv(out / "fig8.csv", ("state", "reward", "note"), rows)
    return {"h": h, "best_reward_per_step": float(h)}


# -- the command -----------------------------------------------------------------------------

def parse_only(text: str | None) -> list[Figure]:
    if not text:
        return list(FIGURES)
    picked = []
    for part in text.split(","):
        part = part.strip()
        key = f"fig{part}" if part.isdigit() else part
        require(key in BY_KEY, f"--only: unknown figure {part!r} (1-14, scope, early, prefill, switch)")
        picked.append(BY_KEY[key])
    return [f for f in FIGURES if f in picked]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="folder for the PNGs, CSVs and summary.json")
    p.add_argument("--report", help="write the reproduction report here (default: OUT/REPRODUCTION.md)")
    p.add_argument("--runs", type=int, default=10, help="runs per curve (default %(default)s, as the paper)")
    p.add_argument("--only", help="comma-separated figures: 1-14, scope, early, prefill, switch")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes (default: all CPUs)")
    p.add_argument("--seed", type=int, default=0, help="root seed; run r of every curve uses seed+r")
    g = p.add_argument_group("budget (smaller than the paper's: for smoke tests)")
    g.add_argument("--episodes", type=int, help="maze episodes per run (paper: 100)")
    g.add_argument("--steps", type=int, help="cliff steps per run (paper: 3000)")
    g.add_argument("--max-steps", type=int, help="cap on a maze episode (default 10000)")


def _check_out(path: str) -> Path:
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {path!r} exists and is not a folder")
    parent = out.parent if str(out.parent) else Path(".")
    if not out.exists() and not parent.is_dir():
        raise ConfigError(f"--out folder {str(parent)!r} does not exist")
    out.mkdir(exist_ok=True)
    if not os.access(out, os.W_OK):
        raise ConfigError(f"--out folder {path!r} is not writable")
    return out


def time_one_run(cfg: RunConfig) -> float:
    """Seconds for run 0 of cfg, alone in this process (for "MBS+R-max is very slow")."""
    t0 = time.perf_counter()
    run_once(cfg, 0)
    return time.perf_counter() - t0


def _figure_entry(f: Figure, cfgs: dict[str, RunConfig], by_cfg: dict, out: Path) -> dict:
    """Draw one figure (PNG + CSV) from its finished runs and measure its curves."""
    entry: dict = {"title": f.title, "kind": f.kind, "png": f"{f.key}.png", "csv": f"{f.key}.csv"}
    if f.kind == "drawing":
        entry["world"] = draw_world(f, out, RunConfig().h)
        return entry
    data = {label: by_cfg[cfg] for label, cfg in cfgs.items()}
    if f.kind == "switch":
        at = switch_step(next(iter(cfgs.values())).steps)
        draw_switch(f, data, at, out)
        entry["curves"] = {c.label: switch_metrics(data[f"{c.label} | switch"], data[c.label], at)
                           for c in f.curves}
        return entry
    plot = {label: data[label] for label in (c.label for c in f.curves)}
    if f.kind == "delay":
        draw_delay(f, plot, out)
    else:
        draw_curves(f, plot, out)
    entry["curves"] = {label: curve_metrics(cfgs[label], data[label]) for label in plot}
    if f.kind == "delay":
        entry["every"], entry["horizon"] = f.every, f.horizon
        entry["mean_curve_settle"] = {label: mean_curve_settle(outs, f.every, f.horizon)
                                      for label, outs in plot.items()}
    if f.kind == "steps":
        entry["smooth"] = f.smooth
    return entry


def main(args: argparse.Namespace) -> int:
    with warnings.catch_warnings():   # all-NaN columns (a tiny budget) are expected, not errors
        warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)
        warnings.filterwarnings("ignore", "Degrees of freedom", RuntimeWarning)
        warnings.filterwarnings("ignore", "All-NaN slice", RuntimeWarning)
        return _main(args)


def _main(args: argparse.Namespace) -> int:
    require(args.runs >= 1, f"--runs must be >= 1, got {args.runs}")
    require(args.jobs >= 1, f"--jobs must be >= 1, got {args.jobs}")
    for name in ("episodes", "steps", "max_steps"):
        v = getattr(args, name)
        require(v is None or v >= 1, f"--{name.replace('_', '-')} must be >= 1, got {v}")
    figs = parse_only(args.only)
    out = _check_out(args.out)
    budget = Budget(runs=args.runs, seed=args.seed, episodes=args.episodes, steps=args.steps,
                    max_steps=args.max_steps)
    t_start = time.perf_counter()

    per_fig = {f.key: figure_configs(f, budget) for f in figs if f.kind != "drawing"}
    unique: dict[RunConfig, None] = {}
    for cfgs in per_fig.values():
        for cfg in cfgs.values():
            unique.setdefault(cfg)
    configs = sorted(unique, key=_cost, reverse=True)
    tasks = [(cfg, r) for cfg in configs for r in range(budget.runs)]
    tasks.sort(key=lambda t: _cost(t[0]), reverse=True)
    guess = sum(expected_steps(cfg) for cfg, _ in tasks)
    print(f"figures: {len(figs)} figure(s), {len(configs)} distinct curve(s), {len(tasks)} run(s) "
          f"on {min(args.jobs, max(len(tasks), 1))} process(es)", file=sys.stderr)
    bar = Progress(guess, "figures")
    results: list[RunOutput | None] = [None] * len(tasks)

    def keep(i: int, res: RunOutput) -> None:
        results[i] = res

    interrupted = False
    try:
        if tasks:
            execute(tasks, min(args.jobs, max(len(tasks), 1)), bar.advance, keep)
    except KeyboardInterrupt:
        interrupted = True
    bar.close()
    t_pool = time.perf_counter() - t_start
    by_cfg: dict[RunConfig, list[RunOutput | None]] = {}
    for (cfg, _), res in zip(tasks, results):
        by_cfg.setdefault(cfg, []).append(res)
    complete = {cfg for cfg, outs in by_cfg.items() if all(o is not None for o in outs)}

    summary: dict = {"runs": budget.runs, "seed": budget.seed, "jobs": args.jobs,
                     "budget": {"episodes": budget.episodes, "steps": budget.steps,
                                "max_steps": budget.max_steps},
                     "incomplete": False, "figures": {}, "settings": []}
    skipped = []
    for f in figs:
        if f.kind != "drawing" and not all(cfg in complete for cfg in per_fig[f.key].values()):
            skipped.append(f.key)            # interrupted before all its runs finished
            continue
        summary["figures"][f.key] = _figure_entry(f, per_fig.get(f.key, {}), by_cfg, out)
        for label, cfg in per_fig.get(f.key, {}).items():
            summary["settings"].append({"figure": f.key, "curve": label, **cfg.to_dict()})

    done = [r for r in results if r is not None]
    timing: dict = {"pool_seconds": t_pool, "tasks": len(tasks), "finished_tasks": len(done),
                    "total_steps": int(sum(sum(r.record.episode_lengths) for r in done))}
    if not interrupted:
        try:
            t_diag = time.perf_counter()
            summary["diagnostics"] = diagnostics(diagnostic_tasks(per_fig, budget.runs),
                                                 min(args.jobs, 2))
            timing["diagnostics_seconds"] = time.perf_counter() - t_diag
            if "fig9" in per_fig:        # the paper could not run MBS+R-max on the cliff: time it
                alone = {}
                for label in ("MBS+R-max", "dSARSA(λ)k (k=5)", "dSARSA(λ)X (kmax=15)"):
                    alone[label] = time_one_run(replace(per_fig["fig9"][label], runs=1))
                timing["cliff_one_run_seconds"] = alone
                timing["cliff_steps_per_run"] = per_fig["fig9"]["MBS+R-max"].steps
        except KeyboardInterrupt:
            interrupted = True
    summary["timing"] = timing
    summary["elapsed_seconds"] = time.perf_counter() - t_start   # all but writing the report

    if interrupted:
        summary["incomplete"] = True
        summary["skipped_figures"] = skipped
        write_json(out / "summary.json", summary)
        print(f"figures: interrupted after {len(done)} of {len(tasks)} runs; wrote {out / 'summary.json'} "
              f"(incomplete) and {len(summary['figures'])} figure(s) whose runs all finished"
              + (f", skipped {', '.join(skipped)}" if skipped else "") + "; no report", file=sys.stderr)
        return 130

    from dsarsa.deploy.reproduction import render
    report = Path(args.report) if args.report else out / "REPRODUCTION.md"
    require(report.parent.is_dir(), f"--report folder {str(report.parent)!r} does not exist")
    text = render(summary, os.path.relpath(out, report.parent))
    tmp = report.with_name(report.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, report)
    write_json(out / "summary.json", summary)
    print(f"figures: {len(figs)} figure(s) in {out}, report {report}; {len(tasks)} runs, "
          f"{timing['total_steps']:,} steps; pool {t_pool:.1f} s, elapsed "
          f"{summary['elapsed_seconds']:.1f} s")
    return 0
