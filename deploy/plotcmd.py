"""`dsarsa plot`: draw results files of `dsarsa run` / `dsarsa up` as one PNG, with the
plotted numbers as a CSV beside it.

A results file is read only if it is a regular file of at most MAX_RESULTS_BYTES, and
only if it holds the results schema (`master/results.results`): a resolved config and a
non-empty list of runs whose lists agree with it. Anything else is one ConfigError
naming the file and the rule.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dsarsa.common.config import DEFAULT_SLIP, DelayDistribution, RunConfig, parse_delay
from dsarsa.common.errors import ConfigError, require
from dsarsa.common.fileio import read_bounded
from dsarsa.deploy.repro.metrics import matrix
from dsarsa.deploy.repro.plots import _band, _plt, moving, save_png, write_csv
from dsarsa.deploy.runargs import check_out_path

MAX_RESULTS_BYTES = 512 << 20
"""A results file's size limit: a bigger file (or /dev/zero) is refused, not read."""
LAST_EPISODES = 10
"""The summary line's tail for episode runs: the mean return of the last 10 episodes."""
PLOTTED_KEYS = ("world", "slip", "delay", "algo", "k", "kmax", "episodes", "steps", "runs", "seed")
"""The config keys a results file must hold (the ones the figure reads). Any other
setting a file lacks (one written before that setting existed) takes RunConfig's default;
an unknown key is refused by RunConfig.from_dict."""
CSV_HEADER = ("curve", "file", "quantity", "x_unit", "x", "mean", "q25", "q75", "runs")


@dataclass
class Results:
    """One checked results file."""

    path: Path
    cfg: RunConfig
    runs: list[dict]
    incomplete: bool
    label: str = ""

    @property
    def by_steps(self) -> bool:
        return self.cfg.steps is not None

    @property
    def predicts(self) -> bool:
        return self.cfg.algo == "dsarsa-x"


# -- reading and checking ----------------------------------------------------------------


def _no_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def _numbers(name: str, values, where: str, integer: bool = False) -> None:
    kinds = (int,) if integer else (int, float)
    require(isinstance(values, list), f"{where}: {name} must be a list, got {type(values).__name__}")
    bad = next((i for i, v in enumerate(values) if type(v) not in kinds), None)
    if bad is not None:
        raise ConfigError(
            f"{where}: {name} must hold only {'integers' if integer else 'numbers'}, "
            f"got {type(values[bad]).__name__} {values[bad]!r:.40} at index {bad}"
        )
    # No NaN, no infinity, and nothing a run could not write (a reward is within ±1e9, so
    # a return within ±1e18): the mean over runs then cannot overflow.
    require(
        integer or all(-1e18 <= v <= 1e18 for v in values),
        f"{where}: {name} must hold only finite numbers within ±1e18",
    )


def check_results(path: Path, data) -> Results:
    """The checked contents of one results file; ConfigError names the first broken rule."""
    where = f"results file {str(path)!r}"
    require(
        isinstance(data, dict),
        f"{where}: not a results file (a JSON object with 'config' and 'runs'), got a JSON {type(data).__name__}",
    )
    missing = [k for k in ("config", "runs") if k not in data]
    require(not missing, f"{where}: not a results file (a JSON object with 'config' and 'runs'), missing {missing}")
    incomplete = data.get("incomplete", False)
    require(type(incomplete) is bool, f"{where}: 'incomplete' must be true or false")
    raw = data["config"]
    require(isinstance(raw, dict), f"{where}: 'config' must be an object")
    absent = sorted(set(PLOTTED_KEYS) - set(raw))
    require(not absent, f"{where}: config is missing keys {absent}")
    try:
        cfg = RunConfig.from_dict(raw).resolve()
    except ConfigError as exc:
        raise ConfigError(f"{where}: config: {exc}") from None
    runs = data["runs"]
    require(isinstance(runs, list), f"{where}: 'runs' must be a list, got {type(runs).__name__}")
    require(runs, f"{where}: no runs (the 'runs' list is empty)")
    for i, run in enumerate(runs):
        _check_run(cfg, run, f"{where} run {i}")
    return Results(path, cfg, runs, incomplete)


def _check_run(cfg: RunConfig, run, where: str) -> None:
    """One run's lists against the config (extra keys, as `dsarsa up` adds, are ignored)."""
    require(isinstance(run, dict), f"{where}: must be an object, got {type(run).__name__}")
    need = ["seed", "episode_returns", "episode_lengths"]
    need += ["step_rewards"] if cfg.steps is not None else []
    need += ["predicted_delay"] if cfg.algo == "dsarsa-x" else []
    missing = [k for k in need if k not in run]
    require(not missing, f"{where}: missing {missing}")
    require(type(run["seed"]) is int and run["seed"] >= 0, f"{where}: seed must be an integer >= 0")
    returns, lengths = run["episode_returns"], run["episode_lengths"]
    _numbers("episode_returns", returns, where)
    _numbers("episode_lengths", lengths, where, integer=True)
    require(all(n >= 0 for n in lengths), f"{where}: episode_lengths must be >= 0")
    require(
        len(returns) == len(lengths),
        f"{where}: episode_returns and episode_lengths differ in length ({len(returns)} vs {len(lengths)})",
    )
    steps = sum(lengths)
    if cfg.steps is None:
        assert cfg.episodes is not None, "resolve() sets --episodes or --steps"
        require(
            1 <= len(returns) <= cfg.episodes,
            f"{where}: must hold 1 to {cfg.episodes} episodes (the config's --episodes), got {len(returns)}",
        )
    else:
        rewards = run["step_rewards"]
        _numbers("step_rewards", rewards, where)
        require(
            1 <= len(rewards) <= cfg.steps,
            f"{where}: step_rewards must hold 1 to {cfg.steps} steps (the config's --steps), got {len(rewards)}",
        )
        require(
            len(rewards) == steps,
            f"{where}: step_rewards holds {len(rewards)} steps but episode_lengths add up to {steps}",
        )
    if cfg.algo == "dsarsa-x":
        k = run["predicted_delay"]
        _numbers("predicted_delay", k, where, integer=True)
        require(len(k) == steps, f"{where}: predicted_delay holds {len(k)} steps but episode_lengths add up to {steps}")
        require(all(0 <= v <= cfg.kmax for v in k), f"{where}: predicted_delay must be in [0, kmax={cfg.kmax}]")


def read_results(path: Path) -> Results:
    data = read_bounded(path, MAX_RESULTS_BYTES, "results file")
    try:
        payload = json.loads(data, parse_constant=_no_constant)
    except (ValueError, RecursionError) as exc:  # ValueError: bad JSON, not UTF-8, NaN
        raise ConfigError(
            f"results file {str(path)!r}: not JSON ({exc.__class__.__name__}: {str(exc)[:120]})"
        ) from None
    return check_results(path, payload)


# -- labels and numbers ------------------------------------------------------------------


def auto_label(cfg: RunConfig) -> str:
    """E.g. 'dsarsa-x kmax=15, wmaze, delay 5' or 'dsarsa-k k=5, cliff slip 0.02, delay 5'."""
    learner = (
        f"dsarsa-x kmax={cfg.kmax}"
        if cfg.algo == "dsarsa-x"
        else "sarsa"
        if cfg.algo == "sarsa"
        else f"{cfg.algo} k={cfg.k}"
    )
    world = cfg.world if len(cfg.world) <= 60 else cfg.world[:57] + "..."
    if cfg.slip != DEFAULT_SLIP.get(cfg.world, 0.0):
        world += f" slip {cfg.slip:g}"
    delay = cfg.delay if len(cfg.delay) <= 30 else cfg.delay[:27] + "..."
    return f"{learner}, {world}, delay {delay}"


def assign_labels(files: Sequence[Results], given: Sequence[str] | None) -> None:
    if given:
        for f, label in zip(files, given):
            f.label = label
        return
    labels = [auto_label(f.cfg) for f in files]
    for i, label in enumerate(labels):
        if labels.count(label) > 1:  # tell identical settings apart by file
            files[i].label = f"{label} [{files[i].path.name}]"
        else:
            files[i].label = label
    seen: dict[str, int] = {}
    for f in files:  # the same file name twice
        seen[f.label] = seen.get(f.label, 0) + 1
        if seen[f.label] > 1:
            f.label = f"{f.label} #{seen[f.label]}"


def _per_run_moving(rows: Sequence[Sequence[float]], window: int) -> np.ndarray:
    """Runs x steps: each run's trailing moving mean over its own steps, NaN-padded."""
    return matrix([moving(np.asarray(r, dtype=float)[None, :], window)[0] for r in rows])


def learning_matrix(f: Results, window: int) -> np.ndarray:
    """Runs x episodes of returns, or runs x steps of the moving mean reward per step."""
    if f.by_steps:
        return _per_run_moving([r["step_rewards"] for r in f.runs], window)
    return matrix([r["episode_returns"] for r in f.runs])


def delay_matrix(f: Results, window: int) -> np.ndarray:
    """Runs x steps of the moving mean of the chosen slave's k."""
    return _per_run_moving([r["predicted_delay"] for r in f.runs], window)


def summary_line(f: Results, window: int) -> str:
    if f.by_steps:
        tail = [np.mean(r["step_rewards"][-window:]) for r in f.runs]
        what = f"reward per step over the last {window} steps {np.mean(tail):.3f}"
    else:
        tail = [np.mean(r["episode_returns"][-LAST_EPISODES:]) for r in f.runs]
        what = f"return over the last {LAST_EPISODES} episodes {np.mean(tail):.2f}"
    line = f"{f.path}: {f.label}: {len(f.runs)} run(s){' (incomplete)' if f.incomplete else ''}, {what}"
    if f.predicts:
        k = [np.mean(r["predicted_delay"][-window:]) for r in f.runs]
        line += f", predicted delay over the last {window} steps {np.mean(k):.2f}"
    return line + " (mean over runs)"


# -- drawing -----------------------------------------------------------------------------


def _rows(f: Results, quantity: str, unit: str, m: np.ndarray, stats) -> list[tuple]:
    x = np.arange(1, m.shape[1] + 1)
    n = np.sum(np.isfinite(m), axis=0)
    return [
        (f.label, str(f.path), quantity, unit, int(xi), repr(float(a)), repr(float(b)), repr(float(c)), int(k))
        for xi, a, b, c, k in zip(x, *stats, n)
    ]


def _true_delay(ax, files: Sequence[Results], colors: dict[str, str]) -> None:
    """A dashed line at the true delay: one grey line if all files share it, else one in
    each file's colour; a schedule is drawn as its steps, a random delay as a band from its
    smallest to its largest delay."""
    delays = {f.cfg.delay for f in files}
    for f in files:
        sched = parse_delay(f.cfg.delay)
        color = "0.3" if len(delays) == 1 else colors[f.label]
        label = f"true delay k = {f.cfg.delay}"  # in the file's colour when they differ
        if isinstance(sched, DelayDistribution):
            ax.axhspan(sched.ks[0], sched.ks[-1], color=color, alpha=0.12, label=label)
        elif len(sched.entries) == 1:
            ax.axhline(sched.initial, ls="--", lw=1.1, color=color, label=label)
        else:
            end = max(len(r["predicted_delay"]) for r in f.runs)
            xs = [at + 1 for at, _ in sched.entries if at < end] + [end]
            ks = [k for at, k in sched.entries if at < end]
            ax.step(xs, ks + ks[-1:], where="post", ls="--", lw=1.1, color=color, label=label)
        if len(delays) == 1:
            return


def draw(files: Sequence[Results], window: int, png: Path, csv_path: Path) -> None:
    plt = _plt()
    plt.rcParams["text.parse_math"] = False  # a label or file name with $...$ is text
    predicting = [f for f in files if f.predicts]
    n_panels = 2 if predicting else 1
    fig, axes = plt.subplots(n_panels, 1, figsize=(11, 4.6 * n_panels), squeeze=False)
    ax1 = axes[0, 0]
    by_steps = files[0].by_steps
    quantity = f"reward per step (moving mean over {window} steps)" if by_steps else "return per episode"
    unit = "step" if by_steps else "episode"
    rows: list[tuple] = []
    colors: dict[str, str] = {}
    for f in files:
        m = learning_matrix(f, window)
        stats = _band(ax1, np.arange(1, m.shape[1] + 1), m, f"{f.label} ({len(f.runs)} runs)")
        colors[f.label] = ax1.lines[-1].get_color()
        rows += _rows(f, quantity, unit, m, stats)
    ax1.set_xlabel("Number of steps" if by_steps else "Number of episodes")
    ax1.set_ylabel(f"Reward per step\n(moving mean, {window} steps)" if by_steps else "Return of the episode")
    ax1.set_title("Learning curve", fontsize=11)
    if predicting:
        ax2 = axes[1, 0]
        for f in predicting:
            m = delay_matrix(f, window)
            stats = _band(
                ax2, np.arange(1, m.shape[1] + 1), m, f"{f.label} ({len(f.runs)} runs)", color=colors[f.label]
            )
            rows += _rows(f, f"predicted delay (moving mean over {window} steps)", "step", m, stats)
        _true_delay(ax2, predicting, colors)
        ax2.set_xlabel("Number of steps" + ("" if by_steps else " (over episodes)"))
        ax2.set_ylabel(f"Predicted delay: k of the chosen\nslave (moving mean, {window} steps)")
        ax2.set_title("dSARSA(λ)X's predicted delay", fontsize=11)
    for ax in axes[:, 0]:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), framealpha=0.9)
    names = ", ".join(f.path.name for f in files)
    fig.suptitle(
        f"{names if len(names) <= 100 else names[:97] + '...'}\n"
        "(line: mean over runs; band: 25-75 percentile over runs)",
        fontsize=10,
    )
    fig.tight_layout()
    save_png(fig, png)
    write_csv(csv_path, CSV_HEADER, rows)


# -- the command -------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Draw results files of `dsarsa run` or `dsarsa up` as one PNG: the learning curve "
        "(return per episode for --episodes runs, the moving mean reward per step for --steps "
        "runs) and, for dsarsa-x, the predicted delay against the true one; each file is one "
        "curve, the mean over its runs with the 25-75 percentile band. The plotted numbers go "
        "to a CSV beside the PNG (same name, .csv; long format: curve, file, quantity, x_unit, "
        "x, mean, q25, q75, runs). Episode-based and step-based files are not mixed in one "
        "figure: plot them separately."
    )
    p.add_argument(
        "results",
        nargs="+",
        metavar="RESULTS.json",
        type=Path,
        help="results files written by `dsarsa run` or `dsarsa up` (--out)",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="FIG.png",
        help="the figure; the CSV of its numbers is written beside it as FIG.csv",
    )
    p.add_argument(
        "--window",
        type=int,
        default=100,
        help="steps of the trailing moving mean for rewards per step and the predicted delay (default %(default)s)",
    )
    p.add_argument(
        "--label",
        action="append",
        default=None,
        metavar="LABEL",
        help="legend label of a file, once per file in order (default: from its config, "
        "e.g. 'dsarsa-x kmax=15, wmaze, delay 5')",
    )


def main(args: argparse.Namespace) -> int:
    require(args.window >= 1, f"--window must be >= 1, got {args.window}")
    labels = args.label
    if labels is not None:
        require(
            len(labels) == len(args.results),
            f"--label given {len(labels)} time(s) for {len(args.results)} results file(s); give one per file or none",
        )
        require(all(s.strip() for s in labels), "--label must not be empty")
        dup = next((s for s in labels if labels.count(s) > 1), None)
        require(dup is None, f"--label values must differ, got {dup!r} twice")
    png = check_out_path(args.out, suffix=".png")
    csv_path = png.with_suffix(".csv")
    require(not csv_path.is_dir(), f"--out {args.out!r}: its CSV {str(csv_path)!r} is a folder")
    files = [read_results(p) for p in args.results]
    kinds = {f.by_steps for f in files}
    if len(kinds) > 1:
        ep = next(f for f in files if not f.by_steps)
        st = next(f for f in files if f.by_steps)
        raise ConfigError(
            f"cannot mix episode-based and step-based results in one figure: "
            f"{str(ep.path)!r} has --episodes {ep.cfg.episodes}, {str(st.path)!r} has "
            f"--steps {st.cfg.steps}; plot them separately"
        )
    assign_labels(files, labels)
    draw(files, args.window, png, csv_path)
    for f in files:
        print(summary_line(f, args.window))
    print(f"  figure: {png}")
    print(f"  data:   {csv_path}")
    return 0
