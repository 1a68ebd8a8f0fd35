"""`dsarsa up --resume RUN_DIR` as written: every flag, --out included, comes from the run
folder's up.json; a flag given with another value than the run's is refused, naming it.

The last test kills a whole `dsarsa up` tree mid-run and resumes it from another folder
with `dsarsa up --resume RUN_DIR` alone; its runs equal `dsarsa run`'s.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from dsarsa.deploy.argparser import ArgumentParser
from dsarsa.deploy.cli import main
from dsarsa.deploy.up import UP_FILE, add_arguments, save_flags
from tests.conftest import HANG_CAP, Output, left_behind, tree_bytes, wait_for

ROOT = Path(__file__).resolve().parents[1]
FAULT = ("--world", "cliff", "--delay", "5", "--kmax", "5", "--steps", "1000", "--runs", "2")


def one_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("dsarsa: error: "), err
    return err


def saved_run(tmp_path: Path, *flags: str) -> tuple[Path, Path]:
    """A run folder as `dsarsa up FAULT FLAGS --out OUT` leaves it: up.json and a journal."""
    p = ArgumentParser()
    add_arguments(p)
    out = tmp_path / "out.json"
    args = p.parse_args([*FAULT, *flags, "--out", str(out)])
    run_dir = tmp_path / "out.run"
    run_dir.mkdir()
    args.journal = str(run_dir / "journal.dsj")
    args.run_id = "saved"
    (run_dir / "journal.dsj").write_bytes(b"")
    save_flags(run_dir, args)
    return run_dir, out


def test_up_without_out_or_resume_names_out(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["up", "--world", "cliff", "--steps", "10"]) == 2
    assert "--out FILE.json is required (unless --resume RUN_DIR" in one_error(capsys)
    assert list(tmp_path.iterdir()) == []


def test_up_json_holds_absolute_paths(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    p = ArgumentParser()
    add_arguments(p)
    args = p.parse_args([*FAULT, "--out", "rel.json"])
    args.journal = "rel.run/journal.dsj"
    Path("rel.run").mkdir()
    save_flags(Path("rel.run"), args)
    flags = json.loads((tmp_path / "rel.run" / UP_FILE).read_text())["flags"]
    assert flags["out"] == str(tmp_path / "rel.json")
    assert flags["journal"] == str(tmp_path / "rel.run" / "journal.dsj")


@pytest.mark.parametrize(
    "flags, named",
    [
        (["--delay", "3"], "--delay '3' contradicts the run's up.json (delay '5')"),
        (["--kmax", "4"], "--kmax 4 contradicts the run's up.json (kmax 5)"),
        (
            ["--out", "{tmp}/other.json"],
            "--out '{tmp}/other.json' contradicts the run's up.json (out '{tmp}/out.json')",
        ),
        (["--insecure"], "--insecure contradicts the run's up.json (insecure False)"),
        (["--no-terminal-update"], "--no-terminal-update contradicts the run's up.json (terminal_update True)"),
        (["--run-dir", "{tmp}/elsewhere.run"], "--run-dir '{tmp}/elsewhere.run' contradicts --resume"),
    ],
)
def test_resume_refuses_a_flag_that_contradicts_up_json(tmp_path, capsys, flags, named):
    run_dir, _ = saved_run(tmp_path)
    flags = [f.format(tmp=tmp_path) for f in flags]
    assert main(["up", "--resume", str(run_dir), *flags]) == 2
    err = one_error(capsys)
    assert named.format(tmp=tmp_path) in err, err
    assert sorted(p.name for p in run_dir.iterdir()) == ["journal.dsj", UP_FILE]  # nothing started


def test_resume_takes_a_flag_equal_to_up_json_and_then_every_flag_from_there(tmp_path, capsys, monkeypatch):
    """The saved --cpus is broken on purpose: the error after loading shows that the flags
    given (equal to the run's, --out as a relative path) passed and up.json's were used."""
    run_dir, out = saved_run(tmp_path, "--cpus", "1-0")
    monkeypatch.chdir(tmp_path)
    assert main(["up", "--resume", str(run_dir), "--kmax", "5", "--out", out.name]) == 2
    assert "--cpus must be like 0,1 or 0-3 (ranges low to high), got '1-0'" in one_error(capsys)


# -- a whole tree killed, then `dsarsa up --resume RUN_DIR` alone ---------------------------


def pids(run_dir: Path) -> dict[str, int]:
    path = run_dir / "pids.json"
    return json.loads(path.read_text()) if path.exists() else {}


def stop_all(procs: list[subprocess.Popen], run_dir: Path) -> dict[str, int]:
    """SIGKILL whatever is left of the runs; the processes that were still alive."""
    for proc in procs:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(20)
    left = left_behind(pids(run_dir))
    for p in left.values():
        os.killpg(p, signal.SIGKILL)
    return left


def dump(text: str, run_dir: Path) -> str:
    logs = sorted(run_dir.glob("*.log"), key=lambda p: (p.name.startswith("slave"), p.name))
    return text + "".join(f"\n--- {p.name}\n{p.read_text()[-4000:]}" for p in logs)


@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)  # its waits give up on a stall (tests/conftest.py); this is for a hang elsewhere
def test_a_whole_tree_killed_mid_run_resumes_with_resume_alone_and_equals_run(tmp_path):
    first = tmp_path / "first"  # up runs here with a relative --out ...
    first.mkdir()
    run_dir = first / "out.run"
    cmd = [sys.executable, "-m", "dsarsa.deploy.cli", "up"]
    up = subprocess.Popen(
        [*cmd, *FAULT, "--progress-every", "250", "--out", "out.json"],
        cwd=first,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    said = Output(up.stdout)
    procs = [up]
    text = ""
    try:
        wait_for(
            lambda: any("run 0 step 500 " in line for line in said.lines) or said.done,
            lambda: (said.chars, tree_bytes(run_dir)),
            what="run 0 step 500",
            dump=lambda: dump(said.text(), run_dir),
        )
        assert not said.done, dump(said.text(), run_dir)
        tree = pids(run_dir)
        for p in [up.pid, *tree.values()]:  # every process of the run at once, up included
            os.kill(p, signal.SIGKILL)
        up.wait()
        assert not left_behind(tree), dump(said.text(), run_dir)
        assert not (first / "out.json").exists() or "runs" in json.loads((first / "out.json").read_text())

        again = subprocess.Popen(
            [*cmd, "--resume", str(run_dir)],
            cwd=ROOT,  # ... resumed from here
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        procs.append(again)
        resumed = Output(again.stdout)
        wait_for(
            lambda: again.poll() is not None and resumed.done,
            lambda: (resumed.chars, tree_bytes(run_dir, first / "out.json")),
            what="the resumed run to end",
            dump=lambda: dump(resumed.text(), run_dir),
        )
        text = resumed.text()
    finally:
        left = stop_all(procs, run_dir)
    assert again.returncode == 0 and not left, dump(text, run_dir)
    assert "resuming run" in text and f"results: {first / 'out.json'}" in text, text
    data = json.loads((first / "out.json").read_text())
    assert any("resumed from the journal at step" in e for e in data["distributed"]["events"]), text
    ref = tmp_path / "run.json"
    assert main(["run", *FAULT, "--out", str(ref)]) == 0
    want = json.loads(ref.read_text())
    assert data["config"] == want["config"] and len(data["runs"]) == len(want["runs"]) == 2
    assert [{k: r[k] for k in w} for r, w in zip(data["runs"], want["runs"])] == want["runs"]
