"""`dsarsa figures` end to end at a tiny budget, and the delay schedule's timing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dsarsa.common import provenance as P
from dsarsa.common.config import RunConfig
from dsarsa.common.provenance import provenance
from dsarsa.deploy.cli import main as cli_main
from dsarsa.deploy.compose import run_once
from dsarsa.deploy.repro.specs import FIGURES


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("figures")
    report = out / "REPORT.md"
    rc = cli_main(
        [
            "figures",
            "--out",
            str(out),
            "--report",
            str(report),
            "--runs",
            "1",
            "--episodes",
            "2",
            "--steps",
            "60",
            "--max-steps",
            "150",
            "--jobs",
            "2",
        ]
    )
    assert rc == 0
    return out, report


@pytest.mark.parametrize("key", [f.key for f in FIGURES])
def test_every_figure_has_a_png_and_a_csv(smoke, key):
    out, _ = smoke
    for suffix in (".png", ".csv"):
        path = out / f"{key}{suffix}"
        assert path.is_file() and path.stat().st_size > 0, path
    assert (out / f"{key}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len((out / f"{key}.csv").read_text(encoding="utf-8").splitlines()) >= 2


def test_curve_ids_are_unique_in_each_figure():
    for f in FIGURES:
        ids = [c.id for c in f.curves]
        assert len(ids) == len(set(ids)), f.key


def test_summary_and_report(smoke):
    out, report = smoke
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert set(summary["figures"]) == {f.key for f in FIGURES}
    for f in FIGURES:  # curves keyed by id, each with its legend label
        if f.curves:
            assert {cid: c["label"] for cid, c in summary["figures"][f.key]["curves"].items()} == {
                c.id: c.label for c in f.curves
            }
    assert summary["elapsed_seconds"] > 0 and summary["runs"] == 1
    assert summary["incomplete"] is False
    assert summary["provenance"] == provenance()
    assert summary["claims"] and all(
        c["verdict"] in ("reproduced", "partly", "not", "inconclusive") for c in summary["claims"]
    )
    text = report.read_text(encoding="utf-8")
    assert "## Claims of section 5" in text and "fig2.png" in text


def test_the_report_quotes_the_settings_not_constants(smoke):
    from dsarsa.deploy.repro.report import render

    out, _ = smoke
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    for s in summary["settings"]:
        if s["algo"] == "mbs-rmax":
            s["rmax_t"] = 7
        if s["figure"] == "fig3":  # as if the world's delay were 3
            s["delay"] = "3"
            s["k"] = 3 if s["k"] == 5 else s["k"]
    text = render(summary, ".")
    assert "T = 7 value-iteration steps" in text and "T = 10" not in text
    assert "a wrong k (4, 6) converges very slowly compared to the true k = 3" in text


def test_only_and_bad_input(tmp_path, capsys):
    rc = cli_main(["figures", "--out", str(tmp_path), "--runs", "1", "--only", "1,8"])
    assert rc == 0
    assert (tmp_path / "fig1.png").stat().st_size > 0 and not (tmp_path / "fig2.png").exists()
    assert cli_main(["figures", "--out", str(tmp_path), "--only", "99"]) == 2
    assert "unknown figure '99'" in capsys.readouterr().err
    assert cli_main(["figures", "--out", str(tmp_path), "--runs", "0"]) == 2


def test_the_report_folder_is_made_as_the_out_folder_is(tmp_path, capsys):
    fresh = tmp_path / "fresh"
    rc = cli_main(
        ["figures", "--out", str(fresh), "--report", str(fresh / "REPORT.md"), "--runs", "1", "--only", "1,8"]
    )
    assert rc == 0 and (fresh / "REPORT.md").is_file() and (fresh / "fig1.png").is_file()
    rc = cli_main(
        [
            "figures",
            "--out",
            str(tmp_path / "figs"),
            "--report",
            str(tmp_path / "doc" / "R.md"),
            "--runs",
            "1",
            "--only",
            "1",
        ]
    )
    assert rc == 0 and "](../figs/fig1.png)" in (tmp_path / "doc" / "R.md").read_text(encoding="utf-8")
    capsys.readouterr()
    rc = cli_main(
        [
            "figures",
            "--out",
            str(tmp_path / "o"),
            "--report",
            str(tmp_path / "no" / "such" / "R.md"),
            "--runs",
            "1",
            "--only",
            "1",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and f"{str(tmp_path / 'no')!r} does not exist" in err, err
    assert not (tmp_path / "no").exists()


def test_summary_records_the_code_and_the_csvs_do_not_depend_on_it(tmp_path, monkeypatch):
    """Two runs of the same figures by code of different versions: summary.json says which
    code made each, and every CSV is byte for byte the same."""
    flags = ["--runs", "1", "--only", "1,3,8", "--episodes", "2", "--max-steps", "150", "--jobs", "1"]
    assert cli_main(["figures", "--out", str(tmp_path / "a"), *flags]) == 0
    monkeypatch.setattr(P, "_dist_version", lambda name: "9.9.9")
    monkeypatch.setattr(P, "_git_commit", lambda start: "f" * 40)
    P.provenance.cache_clear()
    try:
        assert cli_main(["figures", "--out", str(tmp_path / "b"), *flags]) == 0
    finally:
        monkeypatch.undo()
        P.provenance.cache_clear()
    a, b = (json.loads((tmp_path / x / "summary.json").read_text(encoding="utf-8")) for x in "ab")
    assert a["provenance"] == P.provenance()
    assert b["provenance"] == {
        **P.provenance(),
        "dsarsa": "9.9.9",
        "commit": "f" * 40,
        "numpy": "9.9.9",
        "zenoh": "9.9.9",
    }
    csvs = sorted(p.name for p in (tmp_path / "a").glob("*.csv"))
    assert csvs == ["fig1.csv", "fig3.csv", "fig8.csv"]
    for name in csvs:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    assert "commit ffffffffffff" in (tmp_path / "b" / "REPRODUCTION.md").read_text(encoding="utf-8")


def test_delay_schedule_is_applied_at_the_steps_it_names():
    cfg = RunConfig(world="cliff", algo="sarsa", delay="5@0,2@40", steps=80, runs=1).resolve()
    lags = np.asarray(run_once(cfg, 0).lags)
    assert lags.size == 80
    assert (lags[:5] == -1).all()  # the prefill, before the first command arrives
    assert (lags[5:40] == 5).all()  # k = 5 from step 0
    assert (lags[40:42] == 5).all()  # sent before step 40, still under k = 5
    assert (lags[42:] == 2).all()  # sent from step 40 on: k = 2


def test_a_growing_delay_takes_the_prefill_for_the_gap():
    cfg = RunConfig(world="cliff", algo="sarsa", delay="2@0,4@30", steps=60, runs=1).resolve()
    lags = np.asarray(run_once(cfg, 0).lags)
    assert (lags[:2] == -1).all() and (lags[2:30] == 2).all()
    assert (lags[30:32] == 2).all()  # sent at 28, 29 under k = 2
    assert (lags[32:34] == -1).all()  # nothing was sent for steps 32, 33: prefill
    assert (lags[34:] == 4).all()


def test_interrupt_writes_the_finished_figures_and_an_incomplete_summary(tmp_path, monkeypatch, capsys):
    import dsarsa.deploy.repro.running as running

    real = running.execute
    seen = []

    def interrupted_execute(tasks, jobs, on_progress=None, on_result=None):
        def stop_late(i, res):
            seen.append(i)
            if len(seen) == len(tasks):  # Ctrl-C as the last run comes in
                raise KeyboardInterrupt
            on_result(i, res)

        return real(tasks, 1, on_progress, stop_late)

    monkeypatch.setattr(running, "execute", interrupted_execute)
    report = tmp_path / "REPORT.md"
    rc = cli_main(
        [
            "figures",
            "--out",
            str(tmp_path),
            "--report",
            str(report),
            "--runs",
            "1",
            "--only",
            "1,3,8,10",
            "--episodes",
            "2",
            "--steps",
            "60",
            "--max-steps",
            "150",
        ]
    )
    assert rc == 130
    summary = json.loads((tmp_path / "summary.json").read_text(encoding="utf-8"))
    assert summary["incomplete"] is True
    assert summary["timing"]["finished_tasks"] == summary["timing"]["tasks"] - 1
    done, skipped = set(summary["figures"]), set(summary["skipped_figures"])
    assert {"fig1", "fig8"} <= done and len(skipped) == 1 and skipped <= {"fig3", "fig10"}
    for key in done:
        assert (tmp_path / f"{key}.png").stat().st_size > 0 and (tmp_path / f"{key}.csv").stat().st_size > 0
    for key in skipped:
        assert not (tmp_path / f"{key}.png").exists()
    assert not report.exists()
    err = capsys.readouterr().err
    assert "interrupted after" in err and "summary.json" in err


def test_the_discount_sweep_compares_each_discount_and_each_learner_at_its_best():
    from dsarsa.deploy.repro.report import _discount_sweep, _View
    from dsarsa.deploy.repro.specs import RANDOM_ABLATIONS

    # reward per step of r-ack, r, x, reference at each discount
    table = {0.2: (4.5, 3.8, 4.0, 6.5), 0.5: (5.1, 3.9, 4.1, 8.1), 0.8: (7.5, 4.0, 4.4, 7.0), 0.9: (6.0, 4.1, 4.5, 6.0)}
    keys = {0.2: "random-cliff-uniform", **{c["gamma"]: k for k, c in RANDOM_ABLATIONS.items() if "gamma" in c}}
    assert set(keys) == set(table)
    figures, settings = {}, []
    for g, key in keys.items():
        curves = {
            cid: {"label": cid.upper(), "reward_all": {"mean": m, "sd": 0.1}}
            for cid, m in zip(("r-ack", "r", "x", "reference"), table[g])
        }
        figures[key] = {"kind": "steps", "png": f"{key}.png", "title": f"T: {key}", "curves": curves}
        settings += [{"figure": key, "id": cid, "gamma": g} for cid in curves]
    text = "\n".join(_discount_sweep(_View({"figures": figures, "settings": settings}), "."))
    rows = {line.split(" | ")[0].strip("| "): line for line in text.splitlines() if line.startswith("| ")}
    assert rows["0.2 (the paper's)"].endswith("| 20% |")  # (4.5 - 4.0) / (6.5 - 4.0)
    assert rows["0.5"].endswith("| 25% |")  # (5.1 - 4.1) / (8.1 - 4.1)
    assert rows["0.8"].endswith("| 119% |")  # (7.5 - 4.4) / (7.0 - 4.4)
    assert rows["0.9"].endswith("| 100% |")
    # each at its best: r-ack 7.5 (0.8), r 4.1 (0.9), x 4.5 (0.9), reference 8.1 (0.5)
    assert rows["each learner's best"] == (
        "| each learner's best | 7.50 (γ 0.8) | 4.10 (γ 0.9) | 4.50 (γ 0.9) | 8.10 (γ 0.5) | 83% |"
    )  # (7.5 - 4.5) / (8.1 - 4.5)
    assert text.count("](./random-cliff-uniform-gamma") == 3
    # without the sweep's figures, or without the paper's γ to compare them with, no sweep
    only = {"random-cliff-uniform": figures["random-cliff-uniform"]}
    assert _discount_sweep(_View({"figures": only, "settings": settings}), ".") == []
    no_base = {k: f for k, f in figures.items() if k != "random-cliff-uniform"}
    assert _discount_sweep(_View({"figures": no_base, "settings": settings}), ".") == []
