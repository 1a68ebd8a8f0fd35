"""`dsarsa plot`: the figure and its CSV from results files, and one line (exit 2) for
every file or flag it must refuse."""

from __future__ import annotations

import csv
import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from dsarsa.common.config import RunConfig
from dsarsa.deploy.cli import main
from dsarsa.deploy.compose import run_once
from dsarsa.master.results import results, write_json

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def make_results(path: Path, **settings) -> dict:
    cfg = RunConfig(**settings).resolve()
    data = results(cfg, [run_once(cfg, r) for r in range(cfg.runs)])
    write_json(path, data)
    return data


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, tuple[Path, dict]]:
    d = tmp_path_factory.mktemp("results")
    specs = {
        "cliff_x": dict(world="cliff", algo="dsarsa-x", kmax=3, delay="2", steps=300, runs=2),
        "cliff_sarsa": dict(world="cliff", algo="sarsa", steps=300, runs=2, seed=7),
        "maze_x": dict(world="wmaze", algo="dsarsa-x", kmax=3, delay="2", episodes=3, runs=2),
        "maze_k": dict(world="wmaze", algo="dsarsa-k", delay="2", episodes=3, runs=3),
    }
    return {name: (d / f"{name}.json", make_results(d / f"{name}.json", **s)) for name, s in specs.items()}


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def column(rows: list[dict], curve: str, quantity_start: str, name: str) -> np.ndarray:
    picked = [r for r in rows if r["curve"] == curve and r["quantity"].startswith(quantity_start)]
    assert [int(r["x"]) for r in picked] == list(range(1, len(picked) + 1))
    return np.array([float(r[name]) for r in picked])


def trailing_mean(values, w: int) -> np.ndarray:
    """The moving mean written out: step t averages steps max(0, t-w+1)..t."""
    v = np.asarray(values, dtype=float)
    return np.array([v[max(0, t - w + 1) : t + 1].mean() for t in range(len(v))])


def assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    assert width > 300 and height > 300
    assert data[-8:-4] == b"IEND"


def test_step_runs_of_two_algorithms(files, tmp_path, capsys):
    (px, dx), (ps, ds) = files["cliff_x"], files["cliff_sarsa"]
    out = tmp_path / "fig.png"
    assert main(["plot", str(px), str(ps), "--window", "50", "--out", str(out)]) == 0
    assert_png(out)
    assert not list(tmp_path.glob("*.tmp"))
    rows = read_csv(tmp_path / "fig.csv")
    lx, ls = "dsarsa-x kmax=3, cliff, delay 2", "sarsa, cliff, delay 5"
    assert {r["curve"] for r in rows} == {lx, ls}
    for label, data in ((lx, dx), (ls, ds)):
        smooth = np.array([trailing_mean(r["step_rewards"], 50) for r in data["runs"]])
        assert len(column(rows, label, "reward per step", "mean")) == 300
        assert np.allclose(column(rows, label, "reward per step", "mean"), smooth.mean(axis=0), rtol=1e-5)
        assert np.allclose(column(rows, label, "reward per step", "q25"), np.percentile(smooth, 25, axis=0), rtol=1e-5)
        assert np.allclose(column(rows, label, "reward per step", "q75"), np.percentile(smooth, 75, axis=0), rtol=1e-5)
    k = np.array([trailing_mean(r["predicted_delay"], 50) for r in dx["runs"]])
    assert np.allclose(column(rows, lx, "predicted delay", "mean"), k.mean(axis=0), rtol=1e-5)
    assert not column(rows, ls, "predicted delay", "mean").size  # sarsa predicts nothing
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4
    tail = np.mean([np.mean(r["step_rewards"][-50:]) for r in dx["runs"]])
    assert lines[0].startswith(f"{px}: {lx}: 2 run(s)") and f"last 50 steps {tail:.3f}" in lines[0]
    assert lines[2].endswith(str(out)) and lines[3].endswith(str(tmp_path / "fig.csv"))


def test_episode_runs_with_labels_and_unequal_lengths(files, tmp_path, capsys):
    (px, dx), (_pk, dk) = files["maze_x"], files["maze_k"]
    short = json.loads(json.dumps(dk))  # run 2 ends an episode early: NaN-padded
    gone = short["runs"][2]["episode_lengths"].pop()
    short["runs"][2]["episode_returns"].pop()
    write_json(tmp_path / "short.json", short)
    out = tmp_path / "maze.png"
    assert (
        main(["plot", str(px), str(tmp_path / "short.json"), "--out", str(out), "--label", "X", "--label", "known k"])
        == 0
    )
    assert gone >= 1
    assert_png(out)
    rows = read_csv(tmp_path / "maze.csv")
    assert {r["x_unit"] for r in rows if r["quantity"] == "return per episode"} == {"episode"}
    rx = np.array([r["episode_returns"] for r in dx["runs"]], dtype=float)
    assert np.allclose(column(rows, "X", "return per episode", "mean"), rx.mean(axis=0))
    assert np.allclose(column(rows, "X", "return per episode", "q75"), np.percentile(rx, 75, axis=0))
    rk = np.array([r["episode_returns"] for r in dk["runs"]], dtype=float)
    expect = np.append(rk[:, :2].mean(axis=0), rk[:2, 2].mean())
    assert np.allclose(column(rows, "known k", "return per episode", "mean"), expect)
    runs = [int(r["runs"]) for r in rows if r["curve"] == "known k"]
    assert runs == [3, 3, 2]
    lines = capsys.readouterr().out.splitlines()
    last = np.mean([np.mean(r["episode_returns"][-10:]) for r in dx["runs"]])
    assert lines[0].startswith(f"{px}: X: 2 run(s), return over the last 10 episodes {last:.2f}")


def test_an_up_results_file_with_extra_keys_is_drawn(files, tmp_path, capsys):
    data = json.loads(json.dumps(files["cliff_x"][1]))
    data["distributed"] = {"run_id": "r1"}
    data["incomplete"] = True
    for r in data["runs"]:
        r["participants"] = []
    write_json(tmp_path / "up.json", data)
    assert main(["plot", str(tmp_path / "up.json"), "--out", str(tmp_path / "up.png")]) == 0
    assert "(incomplete)" in capsys.readouterr().out
    assert_png(tmp_path / "up.png")


def test_a_file_without_a_setting_added_later_takes_its_default(files, tmp_path, capsys):
    data = json.loads(json.dumps(files["cliff_sarsa"][1]))
    del data["config"]["confidence_window"], data["config"]["rmax_t"]
    write_json(tmp_path / "old.json", data)
    assert main(["plot", str(tmp_path / "old.json"), "--out", str(tmp_path / "old.png")]) == 0
    assert_png(tmp_path / "old.png")


def _write(tmp_path: Path, name: str, content) -> Path:
    p = tmp_path / name
    p.write_text(content if isinstance(content, str) else json.dumps(content))
    return p


def _edited(files, name: str, edit) -> dict:
    data = json.loads(json.dumps(files[name][1]))
    edit(data)
    return data


BAD_FILES = {
    "other schema": (lambda f: {"foo": 1}, "not a results file"),
    "a list": (lambda f: [1, 2], "not a results file"),
    "empty runs": (lambda f: _edited(f, "cliff_x", lambda d: d.update(runs=[])), "no runs"),
    "not json": (lambda f: "{not json", "not JSON"),
    "NaN": (lambda f: json.dumps(files_nan(f)), "not JSON"),
    "bad config": (lambda f: _edited(f, "cliff_x", lambda d: d["config"].update(algo="q")), "--algo must be"),
    "config keys missing": (
        lambda f: _edited(f, "cliff_x", lambda d: d["config"].pop("kmax")),
        "config is missing keys ['kmax']",
    ),
    "unknown config key": (
        lambda f: _edited(f, "cliff_x", lambda d: d["config"].update(colour=1)),
        "unknown config keys ['colour']",
    ),
    "incomplete not bool": (
        lambda f: _edited(f, "cliff_x", lambda d: d.update(incomplete="yes")),
        "'incomplete' must be true or false",
    ),
    "run not an object": (lambda f: _edited(f, "cliff_x", lambda d: d["runs"].append(3)), "run 2: must be an object"),
    "no step rewards": (
        lambda f: _edited(f, "cliff_x", lambda d: d["runs"][0].pop("step_rewards")),
        "run 0: missing ['step_rewards']",
    ),
    "short step rewards": (
        lambda f: _edited(f, "cliff_x", lambda d: d["runs"][1]["step_rewards"].pop()),
        "step_rewards holds 299 steps",
    ),
    "string reward": (
        lambda f: _edited(f, "cliff_sarsa", lambda d: d["runs"][0]["step_rewards"].__setitem__(5, "1")),
        "step_rewards must hold only numbers",
    ),
    "null return": (
        lambda f: _edited(f, "maze_k", lambda d: d["runs"][0]["episode_returns"].__setitem__(0, None)),
        "episode_returns must hold only numbers",
    ),
    "delay above kmax": (
        lambda f: _edited(f, "cliff_x", lambda d: d["runs"][0]["predicted_delay"].__setitem__(0, 4)),
        "predicted_delay must be in [0, kmax=3]",
    ),
    "too many episodes": (
        lambda f: _edited(f, "maze_k", lambda d: d["config"].update(episodes=2)),
        "must hold 1 to 2 episodes",
    ),
}


def files_nan(f) -> dict:
    return _edited(f, "cliff_sarsa", lambda d: d["runs"][0]["step_rewards"].__setitem__(0, float("nan")))


def _one_error_line(capsys, *fragments: str) -> None:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("dsarsa: error: ")
    for fragment in fragments:
        assert fragment in lines[0]


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_a_bad_results_file_is_one_line_and_exit_2(case, files, tmp_path, capsys):
    make, fragment = BAD_FILES[case]
    bad = _write(tmp_path, "bad.json", make(files))
    out = tmp_path / "fig.png"
    assert main(["plot", str(files["cliff_sarsa"][0]), str(bad), "--out", str(out)]) == 2
    _one_error_line(capsys, repr(str(bad)), fragment)
    assert not out.exists() and not out.with_suffix(".csv").exists()


@pytest.mark.timeout(10)
@pytest.mark.parametrize("case", ["missing", "folder", "fifo", "device"])
def test_what_is_not_a_regular_file_is_refused_without_reading(case, tmp_path, capsys):
    path = {
        "missing": tmp_path / "nope.json",
        "folder": tmp_path,
        "fifo": tmp_path / "fifo.json",
        "device": Path("/dev/zero"),
    }[case]
    if case == "fifo":
        os.mkfifo(path)
    assert main(["plot", str(path), "--out", str(tmp_path / "fig.png")]) == 2
    fragment = {
        "missing": "cannot read (No such file or directory)",
        "folder": "is a folder",
        "fifo": "not a regular file",
        "device": "not a regular file",
    }[case]
    _one_error_line(capsys, repr(str(path)), fragment)


def test_an_oversized_file_is_refused(files, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("dsarsa.deploy.plotcmd.MAX_RESULTS_BYTES", 100)
    assert main(["plot", str(files["cliff_sarsa"][0]), "--out", str(tmp_path / "f.png")]) == 2
    _one_error_line(capsys, "larger than 100 bytes")


@pytest.mark.parametrize(
    "flags, fragment",
    [
        (["--out", "{tmp}/fig.svg"], "--out must end in .png, got"),
        (["--out", "{tmp}/no/such/fig.png"], "--out folder"),
        (["--out", "{tmp}/fig.png", "--label", "only one"], "--label given 1 time(s) for 2 results file(s)"),
        (["--out", "{tmp}/fig.png", "--label", "a", "--label", "a"], "--label values must differ"),
        (["--out", "{tmp}/fig.png", "--window", "0"], "--window must be >= 1, got 0"),
    ],
)
def test_a_bad_flag_is_one_line_and_exit_2(flags, fragment, files, tmp_path, capsys):
    argv = ["plot", str(files["cliff_x"][0]), str(files["cliff_sarsa"][0])]
    argv += [f.replace("{tmp}", str(tmp_path)) for f in flags]
    assert main(argv) == 2
    _one_error_line(capsys, fragment)
    assert not list(tmp_path.glob("*.png"))


def test_episode_and_step_files_are_not_mixed(files, tmp_path, capsys):
    argv = ["plot", str(files["maze_x"][0]), str(files["cliff_x"][0]), "--out", str(tmp_path / "f.png")]
    assert main(argv) == 2
    _one_error_line(capsys, "cannot mix episode-based and step-based", "--episodes 3", "--steps 300")
    assert not (tmp_path / "f.png").exists()


def test_identical_settings_get_labels_told_apart(files, tmp_path, capsys):
    p = files["cliff_sarsa"][0]
    twin = tmp_path / "twin.json"
    twin.write_bytes(p.read_bytes())
    assert main(["plot", str(p), str(twin), "--out", str(tmp_path / "f.png")]) == 0
    curves = {r["curve"] for r in read_csv(tmp_path / "f.csv")}
    assert curves == {f"sarsa, cliff, delay 5 [{p.name}]", "sarsa, cliff, delay 5 [twin.json]"}


def test_labels_and_names_with_mathtext_are_drawn_as_text(files, tmp_path, capsys):
    odd = tmp_path / "$\\foo$.json"
    odd.write_bytes(files["cliff_x"][0].read_bytes())
    rc = main(
        [
            "plot",
            str(odd),
            str(files["cliff_sarsa"][0]),
            "--label",
            "$\\frac{$",
            "--label",
            "b",
            "--out",
            str(tmp_path / "m.png"),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    assert_png(tmp_path / "m.png")


def test_the_csv_keeps_every_digit(tmp_path, capsys):
    data = make_results(tmp_path / "a.json", world="wmaze", algo="sarsa", episodes=2, runs=1)
    data["runs"][0]["episode_returns"] = [-1234567.125, -1.0]
    write_json(tmp_path / "a.json", data)
    assert main(["plot", str(tmp_path / "a.json"), "--out", str(tmp_path / "a.png")]) == 0
    rows = read_csv(tmp_path / "a.csv")
    assert float(rows[0]["mean"]) == -1234567.125 and rows[0]["mean"] == "-1234567.125"


def test_nanpercentile_columns_equals_numpys_nanpercentile():
    """The bands' percentiles are np.nanpercentile's numbers, bit for bit, NaN columns included."""
    import warnings

    import numpy as np

    from dsarsa.deploy.repro.plots import nanpercentile_columns

    rng = np.random.default_rng(1)
    for _ in range(100):
        m = rng.normal(size=(int(rng.integers(1, 12)), int(rng.integers(1, 200)))) * rng.uniform(0.1, 1e4)
        m[rng.random(m.shape) < rng.uniform(0, 0.7)] = np.nan
        for q in (25, 75):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
                want = np.nanpercentile(m, q, axis=0)
            assert np.array_equal(nanpercentile_columns(m, q), want, equal_nan=True)
