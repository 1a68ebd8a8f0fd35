"""summary.json: its top level (`summary_head`: the code that made it and the budget) and
one entry per figure, drawn from its finished runs and measured.

Curves are keyed by their id, each with its legend label; `settings_rows` lists every
resolved config the figure ran, which is where the report reads its parameters.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from dsarsa.common.config import DelaySchedule, RunConfig
from dsarsa.common.provenance import provenance
from dsarsa.deploy.repro.metrics import curve_metrics, mean_curve_settle, switch_metrics
from dsarsa.deploy.repro.plots import draw_curves, draw_delay, draw_switch, draw_world
from dsarsa.deploy.repro.specs import Budget, CurveRun, Figure, initial_delay, switch_id
from dsarsa.master.results import RunOutput


def summary_head(budget: Budget, jobs: int) -> dict:
    """summary.json before its figures: the code that made it (`provenance`: version,
    commit, Python, numpy, zenoh), the runs per curve, the root seed and the budget. The
    CSVs beside it hold only plotted data, so they do not depend on the code's version."""
    return {
        "provenance": provenance(),
        "runs": budget.runs,
        "seed": budget.seed,
        "jobs": jobs,
        "budget": {"episodes": budget.episodes, "steps": budget.steps, "max_steps": budget.max_steps},
        "incomplete": False,
        "figures": {},
        "settings": [],
    }


def figure_entry(
    f: Figure, runs: Mapping[str, CurveRun], by_cfg: Mapping[RunConfig, Sequence[RunOutput]], out: Path
) -> dict:
    """Draw one figure (PNG + CSV) from its finished runs and measure its curves."""
    entry: dict = {"title": f.title, "kind": f.kind, "png": f"{f.key}.png", "csv": f"{f.key}.csv"}
    if f.kind == "drawing":
        entry["world"] = draw_world(f, out, RunConfig().h)
        return entry
    recs = {cid: [o.record for o in by_cfg[run.config]] for cid, run in runs.items()}
    if f.kind == "switch":
        (_, old), (at, new) = DelaySchedule.parse(runs[switch_id(f.curves[0].id)].config.delay).entries
        draw_switch(f, [(c.label, runs[c.id].config.world, recs[switch_id(c.id)]) for c in f.curves], at, old, new, out)
        entry["curves"] = {
            c.id: {"label": c.label, **switch_metrics(recs[switch_id(c.id)], recs[c.id], at, old, new)}
            for c in f.curves
        }
        return entry
    plot = [(c.label, recs[c.id]) for c in f.curves]
    if f.kind == "delay":
        draw_delay(f, plot, initial_delay(runs[f.curves[0].id].config.delay), out)
    else:
        draw_curves(f, plot, out)
    entry["curves"] = {c.id: {"label": c.label, **curve_metrics(runs[c.id].config, recs[c.id])} for c in f.curves}
    if f.kind == "delay":
        entry["every"], entry["horizon"], entry["settle_tol"] = f.every, f.horizon, f.settle_tol
        entry["mean_curve_settle"] = {
            c.id: mean_curve_settle(
                recs[c.id], f.every, f.horizon, initial_delay(runs[c.id].config.delay), f.settle_tol
            )
            for c in f.curves
        }
    if f.kind == "steps":
        entry["smooth"] = f.smooth
    return entry


def settings_rows(key: str, runs: Mapping[str, CurveRun]) -> list[dict]:
    """The resolved config of every run of a figure, with the figure key, curve id and label."""
    return [{"figure": key, "id": cid, "label": run.label, **run.config.to_dict()} for cid, run in runs.items()]
