"""Drawing: each figure as a PNG (matplotlib, Agg) with its plotted data as a CSV beside it.

The functions take run records already grouped by curve (legend label first) and the
numbers the axes quote (the true k, the switch step); they compute nothing the report
reads.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dsarsa.common.fileio import atomic_file
from dsarsa.deploy.repro.metrics import matrix
from dsarsa.deploy.repro.specs import Figure
from dsarsa.envsvc.build import wmaze
from dsarsa.envsvc.worlds import Cliff
from dsarsa.master.core import RunRecord


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _band(ax, x, m: np.ndarray, label: str, color=None):
    """The mean over runs as a line, the 25-75 percentile band over runs shaded."""
    mean = np.nanmean(m, axis=0)
    q25, q75 = nanpercentile_columns(m, 25), nanpercentile_columns(m, 75)
    (line,) = ax.plot(x, mean, label=label, lw=1.6, color=color)
    ax.fill_between(x, q25, q75, color=line.get_color(), alpha=0.15, lw=0)
    return mean, q25, q75


def nanpercentile_columns(m: np.ndarray, q: float) -> np.ndarray:
    """np.nanpercentile(m, q, axis=0), the same numbers, one np.percentile call for each
    count of non-NaN values a column has rather than one per column: each column's values
    (NaNs sorted to the end) meet the same linear interpolation over the same count."""
    out = np.full(m.shape[1], np.nan)
    ordered = np.sort(m, axis=0)
    counts = np.count_nonzero(~np.isnan(m), axis=0)
    for c in np.unique(counts):
        if c:
            cols = np.flatnonzero(counts == c)
            out[cols] = np.percentile(ordered[:c, cols], q, axis=0)
    return out


def moving(m: np.ndarray, w: int) -> np.ndarray:
    """Trailing moving average along each row (window w, shorter at the start)."""
    w = max(1, min(w, m.shape[1]))
    c = np.cumsum(np.nan_to_num(m), axis=1)
    c = np.concatenate([np.zeros((m.shape[0], 1)), c], axis=1)
    idx = np.arange(1, m.shape[1] + 1)
    lo = np.maximum(idx - w, 0)
    return (c[:, idx] - c[:, lo]) / (idx - lo)


def write_csv(path: Path, header: Sequence[str], rows) -> None:
    """A CSV of `header`, then `rows`, written atomically (UTF-8, the csv module's line ends)."""
    with atomic_file(path) as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def save_png(fig, path: Path) -> None:
    """`fig` as a PNG at `path` (110 dpi), written atomically; the figure is closed."""
    try:
        with atomic_file(path, text=False) as f:
            fig.savefig(f, format="png", dpi=110)
    finally:
        _plt().close(fig)


def _finish(fig, ax, path: Path, title: str) -> None:
    ax.set_title(title, fontsize=11)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), framealpha=0.9)
    fig.tight_layout()
    save_png(fig, path)


def draw_curves(spec: Figure, curves: Sequence[tuple[str, Sequence[RunRecord]]], out: Path) -> None:
    """Return per episode (kind `episodes`) or smoothed reward per step (`steps`)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10.5, 5))
    rows = []
    episodic = spec.kind == "episodes"
    for label, recs in curves:
        if episodic:
            m = matrix([r.episode_returns for r in recs])
        else:
            m = moving(matrix([r.step_rewards for r in recs]), spec.smooth)
        x = np.arange(1, m.shape[1] + 1)
        shown = label
        if episodic and spec.ylim and np.nanmean(m) < spec.ylim[0]:
            shown = f"{label}: below the axis, mean {np.nanmean(m):.0f}"
        mean, q25, q75 = _band(ax, x, m, shown)
        sd = np.nanstd(m, axis=0, ddof=1) if m.shape[0] > 1 else np.zeros_like(mean)
        lo, hi = np.nanmin(m, axis=0), np.nanmax(m, axis=0)
        rows += [
            (label, int(xi), *(f"{v:.4f}" for v in vals), m.shape[0])
            for xi, *vals in zip(x, mean, sd, q25, q75, lo, hi)
        ]
    if episodic:
        ax.set_xlabel("Number of episodes")
        ax.set_ylabel("Average reward (return of the episode)")
        if spec.ylim:
            ax.set_ylim(*spec.ylim)
            ax.text(
                1.01,
                0.0,
                f"y clipped at {spec.ylim[0]:g};\nfull data in the CSV",
                transform=ax.transAxes,
                fontsize=8,
                color="0.3",
                va="bottom",
            )
    else:
        ax.set_xlabel("Number of steps")
        ax.set_ylabel(f"Average reward per step (moving mean over {spec.smooth} steps)")
    runs = len(curves[0][1]) if curves else 0
    _finish(
        fig,
        ax,
        out / f"{spec.key}.png",
        f"{spec.title}\n(line: mean over {runs} runs; band: 25-75 percentile over runs)",
    )
    write_csv(
        out / f"{spec.key}.csv",
        ("curve", "episode" if episodic else "step", "mean", "sd", "q25", "q75", "min", "max", "runs"),
        rows,
    )


def draw_delay(spec: Figure, curves: Sequence[tuple[str, Sequence[RunRecord]]], true_k: int, out: Path) -> None:
    """The predicted delay, mean ± sd over runs every `every` steps, and the true k."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10.5, 5))
    rows = []
    h, every = spec.horizon, spec.every
    maze = spec.world.startswith("wmaze")
    for i, (label, recs) in enumerate(curves):
        m = matrix([r.predicted_delay for r in recs], h)
        idx = np.arange(0, m.shape[1], every)
        mean = np.nanmean(m[:, idx], axis=0)
        sd = np.nanstd(m[:, idx], axis=0, ddof=1) if m.shape[0] > 1 else np.zeros_like(mean)
        shift = (i - 1) * every * 0.15  # keep the error bars of the curves apart
        ax.errorbar(idx + shift, mean, yerr=sd, label=label, capsize=2, lw=1.2, marker="o", ms=3)
        rows += [(label, int(x), f"{a:.4f}", f"{b:.4f}", m.shape[0]) for x, a, b in zip(idx, mean, sd)]
        if recs[0].episode_lengths and maze:
            first = np.mean([r.episode_lengths[0] for r in recs])
            ax.axvline(first, ls=":", lw=1, color=ax.lines[-1].get_color())
    ax.axhline(true_k, ls="--", color="0.3", lw=1, label=f"true delay k = {true_k}")
    ax.set_xlabel("Number of steps (over episodes)")
    ax.set_ylabel("Predicted delay (k of the chosen slave)")
    ax.set_xlim(-every, h)
    extra = "; dotted: mean end of episode 1" if maze else ""
    runs = len(curves[0][1])
    _finish(fig, ax, out / f"{spec.key}.png", f"{spec.title}\n(mean ± sd over {runs} runs, every {every} steps{extra})")
    write_csv(out / f"{spec.key}.csv", ("curve", "step", "mean", "sd", "runs"), rows)


def draw_switch(
    spec: Figure, curves: Sequence[tuple[str, str, Sequence[RunRecord]]], at: int, old_k: int, new_k: int, out: Path
) -> None:
    """The delay-change ablation: per world (a column), the smoothed predicted delay and
    reward per step of each (label, world, switched runs) curve."""
    plt = _plt()
    worlds = list(dict.fromkeys(world for _, world, _ in curves))
    fig, axes = plt.subplots(2, len(worlds), figsize=(6.5 * len(worlds), 7), sharex=True, squeeze=False)
    rows = []
    runs = 0
    for label, world, recs in curves:
        col = worlds.index(world)
        ax1, ax2 = axes[0, col], axes[1, col]
        runs = len(recs)
        pd = moving(matrix([r.predicted_delay for r in recs]).astype(float), spec.smooth)
        rw = moving(matrix([r.step_rewards for r in recs]), spec.smooth)
        x = np.arange(1, pd.shape[1] + 1)
        m1, *_ = _band(ax1, x, pd, label)
        m2, *_ = _band(ax2, x, rw, label)
        rows += [(label, int(xi), f"{a:.4f}", f"{b:.4f}", pd.shape[0]) for xi, a, b in zip(x, m1, m2)]
        ax1.set_title(world, fontsize=10)
    for col in range(len(worlds)):
        for ax in axes[:, col]:
            ax.axvline(at, ls=":", color="0.3", lw=1)
            ax.grid(alpha=0.3)
        axes[0, col].set_ylabel(f"Predicted delay\n(moving mean, {spec.smooth} steps)")
        axes[1, col].set_ylabel(f"Reward per step\n(moving mean, {spec.smooth} steps)")
        axes[1, col].set_xlabel(f"Number of steps (true delay {old_k}, then {new_k} from step {at})")
        axes[0, col].legend(fontsize=8, loc="center left")
    fig.suptitle(f"{spec.title}\n(line: mean over {runs} runs; band: 25-75 percentile over runs)", fontsize=11)
    fig.tight_layout()
    save_png(fig, out / f"{spec.key}.png")
    write_csv(out / f"{spec.key}.csv", ("curve", "step", "predicted_delay_mean", "reward_mean", "runs"), rows)


def draw_world(spec: Figure, out: Path, h: int) -> dict:
    """Figures 1 and 8 from our own world objects, with the layout as CSV; returns the
    world's numbers the report quotes."""
    plt = _plt()
    if spec.world == "wmaze":
        maze = wmaze()
        dist = maze.distances()
        n_rows, n_cols = len(maze.rows), len(maze.rows[0])
        fig, ax = plt.subplots(figsize=(1.1 * n_cols + 1, 1.1 * n_rows + 1))
        index = {cell: i for i, cell in enumerate(maze.cells)}
        rows: list[tuple] = []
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
        ax.set_title(
            "Figure 1: W-maze (our reconstruction)\ncell: state, shortest steps to GOAL; start uniform over free cells",
            fontsize=9,
        )
        fig.tight_layout()
        save_png(fig, out / "fig1.png")
        write_csv(out / "fig1.csv", ("row", "col", "cell", "state", "steps_to_goal"), rows)
        starts = list(maze.starts)
        return {
            "cells": maze.n_states,
            "rows": n_rows,
            "cols": n_cols,
            "actions": maze.n_actions,
            "mean_steps_to_goal": float(np.mean(dist[starts])),
            "max_steps_to_goal": int(dist[starts].max()),
        }
    cliff = Cliff(h=h)
    fig, ax = plt.subplots(figsize=(1.0 * h + 1, 2.4))
    rows = []
    for i in range(h):
        ax.add_patch(plt.Rectangle((i, 0), 1, 1, facecolor="#dde8f7" if i else "#f7e3c4", edgecolor="0.4"))
        ax.text(i + 0.5, 0.62, f"s{i + 1}", ha="center", fontsize=10)
        ax.text(i + 0.5, 0.25, f"+{cliff.reward(i, 1, i):g}", ha="center", fontsize=9, color="0.25")
        rows.append((i + 1, cliff.reward(i, 1, i), "start" if i == 0 else ""))
    ax.annotate(
        "",
        xy=(0.5, 1.05),
        xytext=(h - 0.5, 1.05),
        arrowprops=dict(arrowstyle="->", connectionstyle="arc3,rad=0.12", color="firebrick"),
    )
    ax.text(h / 2, 1.25, f"RIGHT at s{h}: fall, back to s1", ha="center", color="firebrick", fontsize=9)
    ax.set_xlim(-0.2, h + 0.2)
    ax.set_ylim(-0.2, 2.4)
    ax.axis("off")
    ax.set_title(f"Figure 8: cliff edge, h = {h} (actions LEFT, STAY, RIGHT; reward +i in s_i)", fontsize=9)
    fig.tight_layout()
    save_png(fig, out / "fig8.png")
    write_csv(out / "fig8.csv", ("state", "reward", "note"), rows)
    return {"h": h, "actions": cliff.n_actions, "best_reward_per_step": float(h)}
