"""What to run: the table of figures, each curve with a stable id, and the budget.

A curve lists only the settings that differ from the paper's section-5 defaults, which
`RunConfig.resolve` fills; `curve_config` gives its resolved config under a budget. The
report reads every parameter it quotes (the true k, α, γ, kmax, ...) from those configs,
never from this table's labels.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from dsarsa.common.config import RunConfig, parse_delay
from dsarsa.common.errors import require

#: The worlds' names in prose and titles, and in the switch ablation's legend.
WORLD_NAMES = {
    "wmaze": "W-maze",
    "wmaze-noisy": "noisy W-maze",
    "cliff": "cliff edge",
    "cliff-noisy": "noisy cliff edge",
}
WORLD_SHORT = {"wmaze": "W-maze", "wmaze-noisy": "noisy W-maze", "cliff": "cliff", "cliff-noisy": "noisy cliff"}
#: The learners' names in prose.
ALGO_NAMES = {
    "sarsa": "Sarsa(λ)",
    "dsarsa": "dSARSA(λ)",
    "dsarsa-k": "dSARSA(λ)k",
    "dsarsa-x": "dSARSA(λ)X",
    "dsarsa-r": "dSARSA(λ)R",
    "mbs-rmax": "MBS+R-max",
}

#: The random-delay experiment (beyond the paper): its worlds and its two delays.
RANDOM_WORLDS = ("cliff", "wmaze", "gym:CliffWalking-v1")
RANDOM_DELAYS = {"uniform": "3-7", "peaked": "3:0.1,4:0.2,5:0.4,6:0.2,7:0.1"}
#: Its learners' bound, the delays dsarsa-k is told (the mode: for the uniform every
#: delay is one, and we take the middle; and the maximum), and the constant reference.
RANDOM_KMAX, RANDOM_MODE, RANDOM_MAX, RANDOM_REFERENCE = 10, 5, 7, "5"
#: Ablations of the cliff comparison under the uniform delay, each changing one setting on
#: every learner: a greedier policy, and the discount sweep, whose discounts look further
#: ahead than the cliff's γ = 0.2 (the comparison itself is the sweep's first row).
RANDOM_GREEDIER, RANDOM_GREEDIER_KEY = "softmax:1", "random-cliff-uniform-softmax1"
RANDOM_DISCOUNTS = (0.5, 0.8, 0.9)
RANDOM_ABLATIONS: dict[str, dict[str, object]] = {
    RANDOM_GREEDIER_KEY: {"policy": RANDOM_GREEDIER},
    **{f"random-cliff-uniform-gamma{g:g}": {"gamma": g} for g in RANDOM_DISCOUNTS},
}


@dataclass(frozen=True)
class Curve:
    """One line of a figure: a stable `id` (unique in its figure; the summary and the
    report key on it), its legend `label`, and the settings that differ from the
    figure's world defaults."""

    id: str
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
    every: int = 5  # delay plots: one point every `every` steps
    horizon: int = 200  # delay plots: steps shown
    settle_tol: float = 0.5  # delay plots: the mean curve has settled within this of the true k
    smooth: int = 50  # step plots: moving-average window (steps)
    ylim: tuple[float, float] | None = None
    max_steps: int | None = None  # per-figure episode cap (None: the config's 10000)
    switch_to: int | None = None  # switch: the delay from half the run on


def _comparison(noisy: bool, cliff: bool) -> tuple[Curve, ...]:
    """Figures 2, 5, 9, 12: the reference, the baselines (with their extra α) and ours."""
    if cliff:
        extra = 0.005 if noisy else 0.03  # 5.2.1 / 5.2.2: "also ... α = 0.03 / 0.005"
        main = 0.05 if noisy else 0.3
    else:
        extra = 0.01 if noisy else 0.1  # 5.1.1 / 5.1.2: "also ... α = 0.1 / 0.01"
        main = 0.1 if noisy else 1.0
    kmax = 5 if (noisy and not cliff) else 15  # 5.1.2: "kmax = 5 for dSARSA(λ)X"
    return (
        Curve("sarsa-no-delay", "Sarsa(λ) with no delay", {"algo": "sarsa", "delay": "0"}),
        Curve("sarsa", "Sarsa(λ)", {"algo": "sarsa"}),
        Curve("dsarsa", f"dSARSA(λ) (α={main:g})", {"algo": "dsarsa", "alpha": main}),
        Curve("dsarsa-extra-alpha", f"dSARSA(λ) (α={extra:g})", {"algo": "dsarsa", "alpha": extra}),
        Curve("mbs-rmax", "MBS+R-max", {"algo": "mbs-rmax"}),
        Curve("dsarsa-k", "dSARSA(λ)k (k=5)", {"algo": "dsarsa-k", "k": 5}),
        Curve("dsarsa-x", f"dSARSA(λ)X (kmax={kmax})", {"algo": "dsarsa-x", "kmax": kmax}),
    )


def _wrong_k() -> tuple[Curve, ...]:
    """Figures 3, 6, 10, 13: dSARSA(λ)k told k = 4, 5 (true) and 6."""
    return tuple(Curve(f"k{k}", f"dSARSA(λ)k (k={k})", {"algo": "dsarsa-k", "k": k}) for k in (4, 5, 6))


def _kmax() -> tuple[Curve, ...]:
    """Figures 4, 7, 11, 14: dSARSA(λ)X with kmax 5, 10, 15."""
    return tuple(Curve(f"kmax{m}", f"dSARSA(λ)X (kmax={m})", {"algo": "dsarsa-x", "kmax": m}) for m in (5, 10, 15))


def _figure_table() -> tuple[Figure, ...]:
    figs = [
        Figure("fig1", "Figure 1: the W-maze (our reconstruction)", "wmaze", "drawing"),
        Figure("fig8", f"Figure 8: the cliff edge problem (h = {RunConfig().h})", "cliff", "drawing"),
    ]
    for noisy, (a, b, c) in ((False, (2, 3, 4)), (True, (5, 6, 7))):
        w = "wmaze-noisy" if noisy else "wmaze"
        name = WORLD_NAMES[w]
        figs += [
            Figure(
                f"fig{a}",
                f"Figure {a}: comparison on the {name}",
                w,
                "episodes",
                _comparison(noisy, cliff=False),
                ylim=(-300 if noisy else -200, 0),
            ),
            Figure(
                f"fig{b}",
                f"Figure {b}: dSARSA(λ)k with true and wrong k on the {name}",
                w,
                "episodes",
                _wrong_k(),
                ylim=(-300 if noisy else -200, 0),
            ),
            Figure(
                f"fig{c}",
                f"Figure {c}: predicted delay of dSARSA(λ)X on the {name}",
                w,
                "delay",
                _kmax(),
                every=10 if noisy else 5,
                horizon=600 if noisy else 150,
            ),
        ]
    for noisy, (a, b, c) in ((False, (9, 10, 11)), (True, (12, 13, 14))):
        w = "cliff-noisy" if noisy else "cliff"
        name = WORLD_NAMES[w]
        figs += [
            Figure(f"fig{a}", f"Figure {a}: comparison on the {name}", w, "steps", _comparison(noisy, cliff=True)),
            Figure(f"fig{b}", f"Figure {b}: dSARSA(λ)k with true and wrong k on the {name}", w, "steps", _wrong_k()),
            Figure(
                f"fig{c}",
                f"Figure {c}: predicted delay of dSARSA(λ)X on the {name}",
                w,
                "delay",
                _kmax(),
                every=5,
                horizon=300,
            ),
        ]
    x = {"algo": "dsarsa-x"}
    k = {"algo": "dsarsa-k"}
    noisy_maze = {"world": "wmaze-noisy"}
    wait = "wait until n ≥ k+2"
    switch_to = 2
    figs += [
        Figure(
            "scope",
            "Ablation: confidence scope, episode (paper) vs run",
            "wmaze",
            "episodes",
            (
                Curve("wmaze-episode", "W-maze, scope episode", {**x, "confidence_scope": "episode"}),
                Curve("wmaze-run", "W-maze, scope run", {**x, "confidence_scope": "run"}),
                Curve(
                    "wmaze-noisy-episode",
                    "noisy W-maze, scope episode",
                    {**x, **noisy_maze, "confidence_scope": "episode"},
                ),
                Curve("wmaze-noisy-run", "noisy W-maze, scope run", {**x, **noisy_maze, "confidence_scope": "run"}),
            ),
            ylim=(-300, 0),
        ),
        Figure(
            "early",
            "Ablation: --early-predict off (paper) vs on",
            "wmaze",
            "episodes",
            (
                Curve("k-wait", f"dSARSA(λ)k, {wait}", k),
                Curve("k-early", "dSARSA(λ)k, early predict", {**k, "early_predict": True}),
                Curve("x-wait", f"dSARSA(λ)X, {wait}", x),
                Curve("x-early", "dSARSA(λ)X, early predict", {**x, "early_predict": True}),
                Curve("noisy-k-wait", f"noisy W-maze, dSARSA(λ)k, {wait}", {**k, **noisy_maze}),
                Curve(
                    "noisy-k-early",
                    "noisy W-maze, dSARSA(λ)k, early predict",
                    {**k, **noisy_maze, "early_predict": True},
                ),
            ),
            ylim=(-200, 0),
        ),
        Figure(
            "prefill",
            "Ablation: prefill hold (ours) vs random",
            "wmaze",
            "episodes",
            (
                Curve("k-hold", "dSARSA(λ)k, hold", k),
                Curve("k-random", "dSARSA(λ)k, random", {**k, "prefill": "random"}),
                Curve("x-hold", "dSARSA(λ)X, hold", x),
                Curve("x-random", "dSARSA(λ)X, random", {**x, "prefill": "random"}),
            ),
            ylim=(-200, 0),
        ),
        Figure(
            "switch",
            f"Ablation: delay {RunConfig().delay} → {switch_to} mid-run, confidence window W",
            "cliff",
            "switch",
            tuple(
                Curve(
                    f"{world}-w{w}",
                    f"{WORLD_SHORT[world]}, W={w}" + ("" if w else " (all, the paper)"),
                    {**x, "world": world, "confidence_window": w},
                )
                for world in ("cliff", "cliff-noisy")
                for w in (0, 50, 200)
            ),
            smooth=50,
            switch_to=switch_to,
        ),
    ]
    return tuple(figs)


def random_key(world: str, delay: str) -> str:
    """The random-delay figure of `world` (a RANDOM_WORLDS entry) and delay name."""
    return f"random-{'gym' if world.startswith('gym:') else world}-{delay}"


def _random_table() -> tuple[Figure, ...]:
    """The random-delay experiment: per world and delay, the learners, and the reference
    (dsarsa-k on the constant delay 5, the same curve in both delays' figures)."""
    r = {"algo": "dsarsa-r", "kmax": RANDOM_KMAX}
    figs = []
    for world in RANDOM_WORLDS:
        name = WORLD_NAMES.get(world, world.removeprefix("gym:"))
        for dname, delay in RANDOM_DELAYS.items():
            d = {"delay": delay}
            figs.append(
                Figure(
                    random_key(world, dname),
                    f"Beyond the paper: delay {dname} {delay} on the {name}",
                    world,
                    "steps" if world == "cliff" else "episodes",
                    (
                        Curve("r-ack", "dSARSA(λ)R with acks", {**r, **d, "ack": True}),
                        Curve("r", "dSARSA(λ)R without acks", {**r, **d}),
                        Curve("x", f"dSARSA(λ)X (kmax={RANDOM_KMAX})", {"algo": "dsarsa-x", "kmax": RANDOM_KMAX, **d}),
                        Curve(
                            "k-mode", f"dSARSA(λ)k told k={RANDOM_MODE}", {"algo": "dsarsa-k", "k": RANDOM_MODE, **d}
                        ),
                        Curve("k-max", f"dSARSA(λ)k told k={RANDOM_MAX}", {"algo": "dsarsa-k", "k": RANDOM_MAX, **d}),
                        Curve("sarsa", "Sarsa(λ)", {"algo": "sarsa", **d}),
                        Curve(
                            "reference",
                            f"dSARSA(λ)k, constant delay {RANDOM_REFERENCE}",
                            {"algo": "dsarsa-k", "delay": RANDOM_REFERENCE},
                        ),
                    ),
                )
            )
    # The same comparison with one setting changed on every learner: a greedier policy (how
    # much of the gap is the paper's exploration, softmax β = 0.2 on the cliff, meeting
    # commands held long), and each discount of the sweep (how much is the paper's γ = 0.2,
    # which weighs a fall on a hold's second step at a fifth of its cost).
    for key, change in RANDOM_ABLATIONS.items():
        ((name, value),) = change.items()
        what = value if name == "policy" else f"γ = {value}"
        ab = {**change, "delay": RANDOM_DELAYS["uniform"]}
        figs.append(
            Figure(
                key,
                f"Beyond the paper: delay uniform {RANDOM_DELAYS['uniform']} on the cliff edge, every learner {what}",
                "cliff",
                "steps",
                (
                    Curve("r-ack", "dSARSA(λ)R with acks", {**r, **ab, "ack": True}),
                    Curve("r", "dSARSA(λ)R without acks", {**r, **ab}),
                    Curve("x", f"dSARSA(λ)X (kmax={RANDOM_KMAX})", {"algo": "dsarsa-x", "kmax": RANDOM_KMAX, **ab}),
                    Curve(
                        "reference",
                        f"dSARSA(λ)k, constant delay {RANDOM_REFERENCE}",
                        {"algo": "dsarsa-k", "delay": RANDOM_REFERENCE, **change},
                    ),
                ),
            )
        )
    return tuple(figs)


FIGURES = _figure_table()
RANDOM_FIGURES = _random_table()
BY_KEY = {f.key: f for f in (*FIGURES, *RANDOM_FIGURES)}


def parse_only(text: str | None) -> list[Figure]:
    """The figures `--only` names (the paper's and the ablations when empty, or named
    `paper`; `random`, the random-delay experiment's), in table order."""
    if not text:
        return list(FIGURES)
    picked: list[Figure] = []
    for part in text.split(","):
        part = part.strip()
        if part in ("paper", "random"):
            picked += FIGURES if part == "paper" else RANDOM_FIGURES
            continue
        key = f"fig{part}" if part.isdigit() else part
        require(key in BY_KEY, f"--only: unknown figure {part!r} (1-14, scope, early, prefill, switch, paper, random)")
        picked.append(BY_KEY[key])
    return [f for f in (*FIGURES, *RANDOM_FIGURES) if f in picked]


# -- budgets and configs -----------------------------------------------------------------


@dataclass(frozen=True)
class Budget:
    """The user's scale: runs, seed, and optional overrides of the paper's budgets."""

    runs: int = 10
    seed: int = 0
    episodes: int | None = None  # maze episodes per run (paper: 100)
    steps: int | None = None  # cliff steps per run (paper: 3000)
    max_steps: int | None = None  # cap on a maze episode (default: 10000, or the figure's)


def initial_delay(delay: str) -> int:
    """The true k at step 0 of a resolved `delay` (a K or a K@STEP schedule; a random
    delay's most likely one)."""
    return parse_delay(delay).initial


def switch_step(steps: int) -> int:
    """The delay-change ablation switches at half the run (1500 of the paper's 3000)."""
    return steps // 2


def switch_id(curve_id: str) -> str:
    """The id of a switch curve's run with the delay change (the plain id runs it constant)."""
    return f"{curve_id}|switch"


def curve_config(fig: Figure, curve: Curve, budget: Budget, delay: str | None = None) -> RunConfig:
    """The resolved config of one curve under a budget."""
    s = dict(curve.settings)
    world = s.pop("world", fig.world)
    cfg = RunConfig(world=world, runs=budget.runs, seed=budget.seed, **s)
    if delay is not None:
        cfg = replace(cfg, delay=delay)
    if cfg.family != "cliff":
        cap = budget.max_steps if budget.max_steps is not None else fig.max_steps
        cfg = replace(cfg, episodes=budget.episodes, max_steps=cap)
    else:
        cfg = replace(cfg, steps=budget.steps)
    return cfg.resolve()


@dataclass(frozen=True)
class CurveRun:
    """One resolved config a figure needs: its id, legend and config."""

    id: str
    label: str
    config: RunConfig


def figure_runs(fig: Figure, budget: Budget) -> dict[str, CurveRun]:
    """id -> run for every config a figure needs; a switch figure adds each curve's run
    with the delay changed at half the run, under `switch_id`."""
    out = {c.id: CurveRun(c.id, c.label, curve_config(fig, c, budget)) for c in fig.curves}
    if fig.kind == "switch":
        for c in fig.curves:
            base = out[c.id].config
            assert base.steps is not None, "a switch figure's world (the cliff) runs a step budget"
            at = switch_step(base.steps)
            delay = f"{initial_delay(base.delay)}@0,{fig.switch_to}@{at}"
            out[switch_id(c.id)] = CurveRun(
                switch_id(c.id), f"{c.label} | switch", curve_config(fig, c, budget, delay=delay)
            )
    return out


def cost(cfg: RunConfig) -> float:
    """A rough cost, to start the long runs first so both cores stay busy to the end."""
    width = cfg.n_slaves / 3 if cfg.algo == "dsarsa-x" else 1.0
    if cfg.family == "cliff":
        assert cfg.steps is not None, "curve_config gives the cliff a step budget"
        return cfg.steps * width / 3000
    k_true = initial_delay(cfg.delay)
    wrong = cfg.algo == "dsarsa-k" and cfg.k != k_true
    slow = wrong or cfg.algo in ("sarsa", "dsarsa") and k_true > 0
    assert cfg.episodes is not None, "curve_config gives a maze an episode budget"
    return cfg.episodes * width * (30.0 if wrong and cfg.slip == 0 else 5.0 if slow else 1.0) / 100
