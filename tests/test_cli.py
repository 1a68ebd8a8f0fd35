"""The `dsarsa run` front door: results schema, reproducibility, and one-line errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from dsarsa.common.provenance import provenance
from dsarsa.deploy.cli import main


def run_cli(args, capsys):
    rc = main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--kmax", "-1"], "--kmax must be >= 0, got -1"),
        (["--world", "moon"], "--world must be one of"),
        (["--algo", "ppo"], "--algo must be one of"),
        (["--delay", "-3"], "--delay must be >= 0, got -3"),
        (["--delay", "5@10"], "--delay must start at step 0"),
        (["--policy", "softmax:x"], "parameter must be a number, got 'x'"),
        (["--alpha", "0"], "--alpha must be in (0, 1], got 0.0"),
        (["--algo", "dsarsa-k", "--kmax", "3"], "--kmax applies only to --algo dsarsa-x"),
        (["--episodes", "5", "--steps", "5"], "--episodes and --steps are exclusive"),
        (["--prefill", "9"], "--prefill action index must be >= 0 < 4, got 9"),
        (["--runs", "0"], "--runs must be >= 1, got 0"),
        (["--kmax", "x"], "invalid int value: 'x'"),
        (["--algo", "mbs-rmax", "--alpha", "0.5"], "--alpha does not apply to --algo mbs-rmax"),
        (["--algo", "mbs-rmax", "--lam", "0.9"], "--lam does not apply to --algo mbs-rmax"),
        (["--algo", "mbs-rmax", "--policy", "softmax:0.2"], "--policy does not apply to --algo mbs-rmax"),
        (["--algo", "mbs-rmax", "--confidence-scope", "run"], "do not apply to --algo mbs-rmax"),
        (["--algo", "mbs-rmax", "--confidence-window", "3"], "do not apply to --algo mbs-rmax"),
    ],
)
def test_bad_argument_is_one_line_and_exit_2(args, fragment, tmp_path, capsys):
    rc, out, err = run_cli(["run", *args, "--out", str(tmp_path / "r.json")], capsys)
    assert rc == 2
    assert err.count("\n") == 1 and fragment in err, err
    assert not (tmp_path / "r.json").exists()


def test_mbs_rmax_records_the_policy_it_acts_on(tmp_path, capsys):
    """MBS+R-max acts greedily and has no step size or trace: its config says so."""
    out = tmp_path / "r.json"
    rc, text, _ = run_cli(
        [
            "run",
            "--world",
            "cliff",
            "--algo",
            "mbs-rmax",
            "--policy",
            "greedy",
            "--steps",
            "50",
            "--runs",
            "1",
            "--out",
            str(out),
        ],
        capsys,
    )
    assert rc == 0 and "α=" not in text and "policy=greedy" in text
    cfg = json.loads(out.read_text())["config"]
    assert (cfg["policy"], cfg["alpha"], cfg["lam"]) == ("greedy", None, None)


def test_bad_maze_file_names_line_and_column(tmp_path, capsys):
    maze = tmp_path / "m.txt"
    maze.write_text("..G\n.*.\n")
    rc, _, err = run_cli(["run", "--world", f"maze:{maze}", "--out", str(tmp_path / "r.json")], capsys)
    assert rc == 2
    assert f"maze file {maze} line 2 col 2: unknown character '*'" in err


def test_out_folder_must_exist(tmp_path, capsys):
    rc, _, err = run_cli(["run", "--out", str(tmp_path / "no" / "r.json")], capsys)
    assert rc == 2 and "does not exist" in err


def test_results_schema_for_steps_and_dsarsa_x(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc, text, _ = run_cli(
        [
            "run",
            "--world",
            "cliff",
            "--algo",
            "dsarsa-x",
            "--kmax",
            "3",
            "--steps",
            "150",
            "--runs",
            "2",
            "--jobs",
            "1",
            "--out",
            str(out),
        ],
        capsys,
    )
    assert rc == 0 and "predicted delay" in text
    data = json.loads(out.read_text())
    cfg = data["config"]
    assert cfg["kmax"] == 3 and cfg["alpha"] == 0.3 and cfg["policy"] == "softmax:0.2"
    assert None not in (cfg["alpha"], cfg["gamma"], cfg["lam"], cfg["policy"], cfg["slip"])
    assert [r["seed"] for r in data["runs"]] == [0, 1]
    for r in data["runs"]:
        assert len(r["step_rewards"]) == 150 and len(r["predicted_delay"]) == 150
        assert r["episode_lengths"] == [150] and r["episode_returns"] == [sum(r["step_rewards"])]


def test_episode_runs_omit_step_rewards_and_single_learners_omit_delay(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc, _, _ = run_cli(["run", "--algo", "sarsa", "--episodes", "3", "--runs", "1", "--out", str(out)], capsys)
    assert rc == 0
    (r,) = json.loads(out.read_text())["runs"]
    assert set(r) == {"seed", "episode_returns", "episode_lengths"}
    assert len(r["episode_lengths"]) == 3 and r["episode_returns"] == [-n for n in r["episode_lengths"]]


def test_same_seed_same_results_whatever_the_number_of_worker_processes(tmp_path, capsys):
    common = ["run", "--world", "wmaze-noisy", "--algo", "dsarsa-x", "--episodes", "4", "--runs", "3"]
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert run_cli(common + ["--jobs", "1", "--out", str(a)], capsys)[0] == 0
    assert run_cli(common + ["--jobs", "2", "--out", str(b)], capsys)[0] == 0
    assert json.loads(a.read_text())["runs"] == json.loads(b.read_text())["runs"]


def test_console_script_exit_status(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "dsarsa.deploy.cli",
            "run",
            "--h",
            "1",
            "--world",
            "cliff",
            "--out",
            str(tmp_path / "r.json"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and proc.stderr.strip() == "dsarsa: error: --h must be >= 2, got 1"


def test_early_predict_needs_the_hold_prefill(tmp_path, capsys):
    rc, _, err = run_cli(["run", "--early-predict", "--prefill", "random", "--out", str(tmp_path / "r.json")], capsys)
    assert rc == 2 and "--early-predict needs --prefill hold, got 'random'" in err


def test_cliff_episodes_without_a_step_cap_is_refused(tmp_path, capsys):
    rc, _, err = run_cli(["run", "--world", "cliff", "--episodes", "2", "--out", str(tmp_path / "r.json")], capsys)
    assert rc == 2 and "--episodes on cliff needs --max-steps" in err


def test_a_model_too_large_to_allocate_is_refused_before_running(tmp_path, capsys):
    rc, _, err = run_cli(["run", "--world", "cliff", "--h", "20000000", "--out", str(tmp_path / "r.json")], capsys)
    assert rc == 2 and "model too large" in err and "20000000 states" in err


def test_interrupt_keeps_the_finished_runs(tmp_path, capsys, monkeypatch):
    import dsarsa.deploy.runcmd as runcmd

    real, calls = runcmd.run_once, []

    def interrupted_on_third(cfg, run, progress=None):
        calls.append(run)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(cfg, run, progress)

    monkeypatch.setattr(runcmd, "run_once", interrupted_on_third)
    out = tmp_path / "r.json"
    rc, _, err = run_cli(["run", "--episodes", "2", "--runs", "5", "--jobs", "1", "--out", str(out)], capsys)
    data = json.loads(out.read_text())
    assert rc == 130 and "wrote 2 finished run(s) of 5" in err
    assert data["incomplete"] is True and [r["seed"] for r in data["runs"]] == [0, 1]


@pytest.mark.parametrize(
    "flag, value, fragment",
    [
        ("--step-timeout", "0", "--step-timeout must be > 0 and finite, got 0.0"),
        ("--step-timeout", "nan", "--step-timeout must be > 0 and finite, got nan"),
        ("--env-timeout", "inf", "--env-timeout must be > 0 and finite, got inf"),
        ("--ready-timeout", "nan", "--ready-timeout must be > 0 and finite, got nan"),
        ("--demote-after", "0", "--demote-after must be >= 1, got 0"),
        ("--progress-every", "0", "--progress-every must be >= 1, got 0"),
        ("--link-latency-ms", "5:10", "--link-latency-ms needs 0 <= D <= 60000 and 0 <= J <= D, got '5:10'"),
        ("--link-latency-ms", "inf", "--link-latency-ms needs 0 <= D <= 60000"),
        ("--link-latency-ms", "1e308", "--link-latency-ms needs 0 <= D <= 60000"),
        ("--tick-ms", "inf", "--tick-ms must be in [0, 60000], got inf"),
        ("--tick-ms", "nan", "--tick-ms must be in [0, 60000], got nan"),
    ],
)
def test_up_checks_the_masters_flags_before_starting_anything(flag, value, fragment, tmp_path, capsys):
    out = tmp_path / "r.json"
    rc, _, err = run_cli(
        ["up", "--world", "cliff", "--kmax", "1", "--steps", "10", flag, value, "--out", str(out)], capsys
    )
    assert rc == 2 and err.count("\n") == 1 and fragment in err, err
    assert not out.with_suffix(".run").exists()  # no process was started


@pytest.mark.parametrize(
    "flags, fragment",
    [
        (["--cpus", "1-0"], "--cpus must be like 0,1 or 0-3 (ranges low to high), got '1-0'"),
        (["--listen", "tls/127.0.0.1:0"], "port 0 makes the router pick one the roles cannot know"),
        (["--seed", "1180591620717411303424"], "--seed must be in [0, 2**63 - 1 - runs]"),
        (["--slaves-per-process", "0"], "--slaves-per-process must be in [1, 1025], got 0"),
        (["--external-slaves", "0,0-1"], "--external-slaves '0,0-1': slave(s) [0] in two processes"),
        (["--external-slaves", "1-1"], "--external-slaves must be K or LO-HI"),
    ],
)
def test_up_refuses_flags_that_would_fail_after_the_start(flags, fragment, tmp_path, capsys):
    out = tmp_path / "r.json"
    rc, _, err = run_cli(["up", "--world", "cliff", "--kmax", "1", "--steps", "10", *flags, "--out", str(out)], capsys)
    assert rc == 2 and err.count("\n") == 1 and fragment in err, err
    assert not out.with_suffix(".run").exists()


@pytest.mark.parametrize("k", ["3-1", "2-2", "0,2", "-1", "1025", "0-1025", "k"])
def test_a_slave_process_takes_k_or_lo_hi_and_a_bad_one_is_one_line_exit_2(k, capsys):
    rc, _, err = run_cli(["slave", "--k", k, "--run-id", "r", "--insecure", "--connect", "tcp/127.0.0.1:9"], capsys)
    assert rc == 2 and err.count("\n") == 1, err
    assert f"--k must be K or LO-HI (a group of consecutive slaves, LO < HI), every k in [0, 1024], got '{k}'" in err


def test_out_and_run_dir_are_checked_before_any_work(tmp_path, capsys):
    folder = tmp_path / "x.json"
    folder.mkdir()
    rc, _, err = run_cli(["run", "--world", "cliff", "--steps", "10", "--out", str(folder)], capsys)
    assert rc == 2 and "is a folder" in err, err
    rc, _, err = run_cli(["run", "--world", "cliff", "--steps", "10", "--out", "/proc/r.json"], capsys)
    assert rc == 2 and "'/proc/r.json' cannot be written" in err, err
    afile = tmp_path / "taken"
    afile.write_text("")
    rc, _, err = run_cli(
        ["up", "--world", "cliff", "--steps", "10", "--run-dir", str(afile), "--out", str(tmp_path / "r.json")], capsys
    )
    assert rc == 2 and "exists and is not a folder" in err, err
    under = afile / "run"  # its parent is a file: the folder cannot be made
    rc, _, err = run_cli(
        ["up", "--world", "cliff", "--steps", "10", "--run-dir", str(under), "--out", str(tmp_path / "r.json")], capsys
    )
    assert rc == 2 and err.count("\n") == 1, err
    assert f"--run-dir {str(under)!r} cannot be written (Not a directory)" in err, err


def test_the_summary_of_no_finished_run_says_so():
    from dsarsa.deploy.report import summary

    text = summary({"config": {"algo": "dsarsa-x", "world": "cliff"}, "runs": []}, 1.0)
    assert text.startswith("dsarsa dsarsa-x on cliff: no run finished") and "-1" not in text


def test_version_is_one_line_of_the_code_and_its_versions_and_imports_no_zenoh():
    here = provenance()
    code = (
        "import sys\nfrom dsarsa.deploy.cli import main\n"
        "try:\n    main(['--version'])\nexcept SystemExit as exc:\n    status = exc.code\n"
        "print('zenoh' in sys.modules, 'dsarsa.deploy.runargs' in sys.modules, status, file=sys.stderr)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, "COLUMNS": "20"}
    )  # argparse would wrap at 20
    assert proc.stderr.split() == ["False", "False", "0"], proc.stderr
    assert proc.stdout.count("\n") == 1, proc.stdout
    line = proc.stdout.strip()
    assert line.startswith(f"dsarsa {here['dsarsa']} (") and line.endswith(")"), line
    for part in (f"Python {here['python']}", f"numpy {here['numpy']}", f"zenoh {here['zenoh']}"):
        assert part in line, (part, line)
    assert here["commit"] is None or f"commit {here['commit'][:12]}" in line, line
    script = subprocess.run([sys.executable, "-m", "dsarsa.deploy.cli", "--version"], capture_output=True, text=True)
    assert script.returncode == 0 and script.stdout == proc.stdout and script.stderr == ""


def test_a_leftover_temporary_file_beside_out_does_not_block_a_run(tmp_path):
    """Writes go through uniquely named temporary files, so a stale OUT.json.tmp (left by a
    crash) neither blocks the write check nor the write."""
    from dsarsa.deploy.runargs import check_out_path

    out = tmp_path / "a.json"
    (tmp_path / "a.json.tmp").write_text("")
    assert check_out_path(str(out)) == out
    assert (
        main(
            [
                "run",
                "--world",
                "cliff",
                "--delay",
                "1",
                "--algo",
                "sarsa",
                "--steps",
                "20",
                "--runs",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert json.loads(out.read_text())["runs"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "a.json.tmp"]
