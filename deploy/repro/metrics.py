"""The measured numbers: pure functions of run records and of what the diagnostics observed.

Nothing here runs a learner or reads a file. The true k of a curve is passed in (the
callers read it from the curve's resolved config); stats are {mean, sd, n, min, max}
over runs, with sd the sample standard deviation.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from dsarsa.common.config import RunConfig
from dsarsa.deploy.repro.specs import initial_delay
from dsarsa.master.core import RunRecord


def matrix(rows: Sequence[Sequence[float]], length: int | None = None) -> np.ndarray:
    """Runs x items, padded with NaN where a run is shorter."""
    n = length if length is not None else max((len(r) for r in rows), default=0)
    m = np.full((len(rows), n), np.nan)
    for i, r in enumerate(rows):
        r = list(r)[:n]
        m[i, : len(r)] = r
    return m


def stats(values) -> dict:
    """mean, sd (ddof 1; 0 for one value), n, min and max of the finite values."""
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if not a.size:
        return {"mean": None, "sd": None, "n": 0}
    return {
        "mean": float(a.mean()),
        "sd": float(a.std(ddof=1)) if a.size > 1 else 0.0,
        "n": int(a.size),
        "min": float(a.min()),
        "max": float(a.max()),
    }


def warmup_mask(lengths: Sequence[int], warmup: int) -> np.ndarray:
    """True at the steps whose index inside their episode is >= warmup."""
    return np.concatenate([np.arange(n) >= warmup for n in lengths]) if lengths else np.zeros(0, bool)


def settle_step(pred: Sequence[int] | np.ndarray, lengths: Sequence[int], true_k: int, limit: int) -> int | None:
    """The first global step g from which the chosen k equals true_k on every step up to
    `limit`, leaving out each episode's first true_k + 2 steps (Algorithm 1 line 10: the
    true slave makes no prediction before n = k + 2, and its confidence is reset each
    episode under the paper's scope). None if it is still wrong at step limit - 1."""
    p = np.asarray(pred[:limit])
    ok = (p == true_k) | ~warmup_mask(lengths, true_k + 2)[: p.size]
    bad = np.flatnonzero(~ok)
    if not bad.size:
        return 0
    g = int(bad[-1]) + 1
    return g if g < p.size else None


def curve_metrics(
    cfg: RunConfig, recs: Sequence[RunRecord], settle_episodes: int = 10, early_episodes: int = 3
) -> dict:
    """A curve's numbers: returns (maze) or rewards (cliff); for dsarsa-x also how often
    and from when on the master chooses the true k. On the maze, 'settled' is judged up
    to the end of episode `settle_episodes`, and counted within the first episode and
    within the first `early_episodes`."""
    m: dict = {"runs": len(recs), "total_steps": int(sum(sum(r.episode_lengths) for r in recs))}
    maze = cfg.steps is None
    if maze:
        ret = matrix([r.episode_returns for r in recs])
        length = matrix([r.episode_lengths for r in recs])
        m["first_episode_steps"] = stats(length[:, 0])
        m["return_last10"] = stats(np.nanmean(ret[:, -10:], axis=1))
        m["return_all"] = stats(np.nanmean(ret, axis=1))
        m["truncated_episodes"] = int(np.sum(length >= (cfg.max_steps or np.inf)))
        m["max_steps"] = cfg.max_steps
    else:
        rew = matrix([r.step_rewards for r in recs])
        tail = max(rew.shape[1] // 10, 1)
        m["reward_all"] = stats(np.nanmean(rew, axis=1))
        m["reward_last10pct"] = stats(np.nanmean(rew[:, -tail:], axis=1))
        m["reward_first10pct"] = stats(np.nanmean(rew[:, :tail], axis=1))
    if cfg.algo != "dsarsa-x":
        return m
    true_k = initial_delay(cfg.delay)
    hits, settles, in_first, in_early, ep1 = [], [], [], [], []
    for r in recs:
        p = np.asarray(r.predicted_delay)
        keep = warmup_mask(r.episode_lengths, true_k + 2)[: p.size]
        hits.append(float(np.mean(p[keep] == true_k)) if keep.any() else np.nan)
        ends = np.cumsum(r.episode_lengths)
        limit = int(ends[min(settle_episodes - 1, len(ends) - 1)]) if maze else p.size
        g = settle_step(p, r.episode_lengths, true_k, limit)
        settles.append(np.nan if g is None else g)
        if maze:
            g1 = settle_step(p, r.episode_lengths, true_k, int(ends[0]))
            ep1.append(np.nan if g1 is None else g1)
            in_first.append(g is not None and g < ends[0])
            in_early.append(g is not None and g < ends[min(early_episodes - 1, len(ends) - 1)])
    m["true_k"] = true_k
    m["true_k_share"] = stats(hits)
    m["settle_step"] = stats(settles)
    m["settle_unsettled_runs"] = int(np.sum(~np.isfinite(np.asarray(settles, float))))
    m["settle_limit"] = f"end of episode {settle_episodes}" if maze else "end of the run"
    if maze:
        m["settle_episodes"], m["early_episodes"] = settle_episodes, early_episodes
        m["settle_step_within_episode1"] = stats(ep1)
        m["settled_within_episode1_runs"] = int(np.sum(np.isfinite(np.asarray(ep1, float))))
        m["settled_in_first_episode"] = int(sum(in_first))
        m["settled_in_early_episodes"] = int(sum(in_early))
    return m


def mean_curve_settle(recs: Sequence[RunRecord], every: int, horizon: int, true_k: int, tol: float) -> int | None:
    """The Figure-4 reading: the first plotted step (every `every` steps) from which the
    mean predicted delay over runs stays within `tol` of true_k up to `horizon`."""
    m = matrix([r.predicted_delay for r in recs], horizon)
    idx = np.arange(0, m.shape[1], every)
    mean = np.nanmean(m[:, idx], axis=0)
    bad = np.flatnonzero(~(np.abs(mean - true_k) <= tol))
    if not bad.size:
        return 0
    j = int(bad[-1]) + 1
    return int(idx[j]) if j < idx.size else None


def steps_to_switch(pred: Sequence[int], at: int, new_k: int) -> int | None:
    """Steps after `at` until the chosen k is new_k on every later step; None if the last
    step's choice is still another k (or the run ends at `at`)."""
    after = np.asarray(pred[at:])
    bad = np.flatnonzero(after != new_k)
    g = 0 if not bad.size else int(bad[-1]) + 1
    return None if g >= after.size else g


def switch_metrics(
    switched: Sequence[RunRecord], constant: Sequence[RunRecord], at: int, old_k: int, new_k: int
) -> dict:
    """The delay change old_k -> new_k at step `at`: steps until the choice is new_k for
    good, its share and the reward after the change; and, with the delay constant at
    old_k, the share of old_k (after the first old_k + 2 steps) and the reward."""
    delays, rewards_after, share_after = [], [], []
    for r in switched:
        after = np.asarray(r.predicted_delay[at:])
        share_after.append(float(np.mean(after == new_k)) if after.size else np.nan)
        g = steps_to_switch(r.predicted_delay, at, new_k)
        delays.append(np.nan if g is None else g)
        rewards_after.append(float(np.mean(r.step_rewards[at:])) if after.size else np.nan)
    const_share, const_reward = [], []
    for r in constant:
        p = np.asarray(r.predicted_delay)
        const_share.append(float(np.mean(p[old_k + 2 :] == old_k)))
        const_reward.append(float(np.mean(r.step_rewards)))
    return {
        "switch_at": at,
        "delay_before": old_k,
        "delay_after": new_k,
        "steps_to_switch": stats(delays),
        "never_switched_runs": int(np.sum(~np.isfinite(np.asarray(delays, float)))),
        "share_new_k_after_switch": stats(share_after),
        "reward_after_switch": stats(rewards_after),
        "constant_share_true_k": stats(const_share),
        "constant_reward": stats(const_reward),
    }


# -- over what the diagnostics observed ----------------------------------------------------


def tie_counts(choices: Iterable[tuple[int, int, int, Mapping[int, float]]], true_k: int, early: int) -> dict:
    """Of the master's choices (episode, step, chosen k, each slave's confidence) after
    warm-up (step >= true_k + 2) that are not slave true_k: how many, and how many were an
    exact confidence tie with slave true_k (broken at random, Algorithm 2 line 8); over
    all episodes ('all') and over the first `early` episodes ('early')."""
    count = {"all": [0, 0], "early": [0, 0]}  # [wrong choices, ties]
    for episode, step, chosen, conf in choices:
        if step < true_k + 2 or chosen == true_k:
            continue
        tie = int(conf[chosen] == conf[true_k])
        for scope in ("all", "early") if episode < early else ("all",):
            count[scope][0] += 1
            count[scope][1] += tie
    return {
        "early_episodes": early,
        **{
            f"{scope}_{name}": v
            for scope, (w, t) in count.items()
            for name, v in (("wrong_choices", w), ("ties", t), ("tie_share", t / w if w else None))
        },
    }


def warmup_excess(lengths: Sequence[int], start_distances: Sequence[int], k: int, last: int = 10) -> list[int]:
    """Steps above the hold optimum (k held steps + the shortest path from the episode's
    start state) of each of the last `last` episodes."""
    n = len(lengths)
    return [int(lengths[e]) - k - int(start_distances[e]) for e in range(max(0, n - last), n)]


def warmup_summary(
    recs: Sequence[RunRecord],
    start_distances: Sequence[Sequence[int]],
    k: int,
    max_start_distance: int,
    long_factor: int = 4,
) -> dict:
    """One variant of the warm-up diagnostic over its runs: returns, the last 10 episodes'
    excess steps (`warmup_excess`), and their long tail: the runs whose longest late
    episode takes at least long_factor x (k + the longest shortest path) steps."""
    rets, last10, excess, longest = [], [], [], []
    for r, dist in zip(recs, start_distances):
        rets.append(float(np.mean(r.episode_returns)))
        last10.append(float(np.mean(r.episode_returns[-10:])))
        excess += warmup_excess(r.episode_lengths, dist, k)
        longest.append(max(r.episode_lengths[-10:]))
    long_at = long_factor * (k + max_start_distance)
    ex = np.asarray(excess, float)
    return {
        "return_all": stats(rets),
        "return_last10": stats(last10),
        "excess_last10_median": float(np.median(ex)),
        "excess_last10_mean": float(ex.mean()),
        "excess_last10_zero_share": float(np.mean(ex == 0)),
        "longest_last10": int(max(longest)),
        "long_at": long_at,
        "runs_with_long_last10": int(sum(x >= long_at for x in longest)),
    }
