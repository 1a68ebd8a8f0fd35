"""The run journal (common/journal.py) and `dsarsa replay` (deploy/replaycmd.py).

The format: records round-trip; a torn tail is cut back to the last whole record at
every offset; a corrupt middle and a garbage length are refused with the offset, without
a large allocation. Replay: a journal re-derives its results (in one process, and from a
real `dsarsa up`), and a doctored journal or results file is caught with exit status 1.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import struct
import subprocess
import sys
import tracemalloc
import zlib
from pathlib import Path

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dsarsa.common import journal as J
from dsarsa.common.errors import ConfigError
from dsarsa.common.messages import NO_ACTION, Command, Feedback, Proposal
from dsarsa.common.provenance import provenance
from dsarsa.common.seeding import run_seed
from dsarsa.deploy.cli import main
from dsarsa.deploy.compose import run_once
from dsarsa.deploy.runargs import ArgumentParser, add_run_arguments, config_from_args
from dsarsa.master.results import results, write_json
from tests.conftest import GRACE, HANG_CAP, Output, describe, left_behind, stop, tree_bytes, wait_for

ROOT = Path(__file__).resolve().parents[1]
STANDARD = ("seed", "episode_returns", "episode_lengths", "step_rewards", "predicted_delay")
CLIFF = ("--world", "cliff", "--delay", "2", "--kmax", "3", "--steps", "400", "--runs", "1")


def config(*flags: str):
    p = ArgumentParser()
    add_run_arguments(p)
    return config_from_args(p.parse_args([*flags, "--out", "unused.json"]))


def header(results_path: str | None = None, config: dict | None = None) -> J.Header:
    return J.Header("test", config or {}, 0, results_path, "2025-01-01T00:00:00Z")


def step(n: int, last: bool = False) -> J.Step:
    fb = Feedback(0, n, NO_ACTION if n == 0 else n % 4, -1.0 * n, n % 7, last, False)
    if last:
        return J.Step(fb, [], None, None)
    props = [Proposal(0, n, k, (n + k) % 4, k / 3) for k in range(4)]
    return J.Step(fb, props, Command(0, n, props[2].action), 2)


def frames(data: bytes) -> list[tuple[int, bytes]]:
    """(offset, payload) of each record of a journal's bytes (whole ones only)."""
    out, off = [], 0
    while off + 8 <= len(data):
        length, _ = struct.unpack_from("<II", data, off)
        out.append((off, data[off + 8 : off + 8 + length]))
        off += 8 + length
    return out


def small_journal(path: Path, steps: int = 4) -> list[J.Record]:
    recs = [header(), J.RunBegin(0, 0), J.EpisodeBegin(0), *(step(n) for n in range(steps))]
    w = J.JournalWriter.create(path, recs[0])
    for r in recs[1:]:
        w.write(r)
    w.close()
    return recs + [J.Close(None)]


# -- the format --------------------------------------------------------------------------


def test_every_record_round_trips_and_the_observer_writes_step_records(tmp_path):
    path = tmp_path / "j.dsj"
    recs = [
        header("/x/r.json", {"world": "cliff", "kmax": 3}),
        J.RunBegin(0, 5),
        J.EpisodeBegin(0),
        step(0),
        step(1),
        step(2, last=True),
        J.RunEnd(0, 2, 1),
    ]
    w = J.JournalWriter.create(path, recs[0])
    for r in recs[1:3]:
        w.write(r)
    for s in recs[3:6]:  # as MasterLoop's observer: (fb, proposals, chosen proposal)
        chosen = next((p for p in s.proposals if p.k == s.chosen), None)
        w.step(s.feedback, s.proposals, chosen)
    w.end(0, 2, 1)
    w.close("stopped")
    got, scan = J.read_all(path)
    assert got == recs + [J.Close("stopped")]
    assert scan.torn == 0 and scan.end == path.stat().st_size
    assert got[3].participants == [0, 1, 2, 3]
    data = path.read_bytes()
    first = frames(data)[0]
    assert msgpack.unpackb(first[1])["format"] == J.FORMAT == "dsarsa-journal/1"
    assert struct.unpack_from("<II", data)[1] == zlib.crc32(first[1])


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(-1, 2**31),
            st.floats(allow_nan=False),
            st.integers(0, 2**40),
            st.booleans(),
            st.booleans(),
            st.lists(st.tuples(st.integers(0, 1024), st.integers(0, 50), st.floats(0, 1)), max_size=20),
        ),
        min_size=1,
        max_size=5,
    )
)
def test_step_records_round_trip_any_values(tmp_path_factory, steps):
    path = tmp_path_factory.mktemp("rt") / "j.dsj"
    w = J.JournalWriter.create(path, header())
    want = []
    for n, (action, reward, state, done, trunc, props) in enumerate(steps):
        fb = Feedback(1, n, action, reward, state, done, trunc)
        ps = [Proposal(1, n, k, a, c) for k, a, c in props]
        chosen = ps[0] if ps else None
        w.step(fb, ps, chosen)
        want.append(J.Step(fb, ps, Command(1, n, chosen.action) if chosen else None, chosen.k if chosen else None))
    w.close()
    got, _ = J.read_all(path)
    assert got[1:-1] == want


def test_a_torn_tail_is_cut_back_to_the_last_whole_record_at_every_offset(tmp_path):
    whole = tmp_path / "whole.dsj"
    recs = small_journal(whole)
    data = whole.read_bytes()
    start = frames(data)[-1][0]  # the last record (the close)
    path = tmp_path / "j.dsj"
    for cut in range(start + 1, len(data)):
        path.write_bytes(data[:cut])
        got, scan = J.read_all(path)  # reading reports and does not touch the file
        assert got == recs[:-1] and (scan.end, scan.torn) == (start, cut - start), cut
        assert path.stat().st_size == cut
        w, rec = J.JournalWriter.open_append(path)
        assert rec.records == recs[:-1] and rec.cut == cut - start and f"offset {start}" in rec.note
        assert path.stat().st_size == start
        w.close()
        got, scan = J.read_all(path)
        assert got == recs and scan.torn == 0, cut


def test_a_bad_checksum_on_the_last_record_or_a_zero_filled_tail_is_a_torn_tail(tmp_path):
    path = tmp_path / "j.dsj"
    recs = small_journal(path)
    data = path.read_bytes()
    start = frames(data)[-1][0]
    path.write_bytes(data[:-1] + bytes([data[-1] ^ 0xFF]))
    w, rec = J.JournalWriter.open_append(path)
    w.close()
    assert rec.cut == len(data) - start and "bad checksum" in rec.note
    assert J.read_all(path)[0] == recs
    path.write_bytes(data + bytes(4096))  # a power cut's unwritten, zero-filled end
    w, rec = J.JournalWriter.open_append(path)
    w.close()
    assert rec.cut == 4096 and J.read_all(path)[0] == recs + [J.Close(None)]


def test_more_than_a_record_of_data_after_a_bad_record_is_not_a_torn_tail(tmp_path):
    path = tmp_path / "j.dsj"
    small_journal(path)
    data = path.read_bytes()
    start = frames(data)[-1][0]
    with open(path, "r+b") as f:  # bad last checksum, then zeros, then a byte
        f.seek(len(data) - 1)
        f.write(bytes([data[-1] ^ 0xFF]))
        f.truncate(start + 8 + J.MAX_RECORD + 64)
        f.seek(0, os.SEEK_END)
        f.write(b"x")
    with pytest.raises(ConfigError, match=f"offset {start} .*more than one record's worth"):
        J.JournalWriter.open_append(path)
    assert path.stat().st_size == start + 8 + J.MAX_RECORD + 65


def test_a_corrupt_middle_is_refused_with_its_offset_and_left_as_it_is(tmp_path, capsys):
    path = tmp_path / "j.dsj"
    small_journal(path)
    data = bytearray(path.read_bytes())
    off, payload = frames(bytes(data))[3]  # the first step record
    data[off + 8 + len(payload) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(ConfigError, match=f"corrupt record at offset {off} \\(bad checksum\\)"):
        J.read_all(path)
    with pytest.raises(ConfigError, match=f"offset {off}"):
        J.JournalWriter.open_append(path)
    assert path.read_bytes() == bytes(data)
    rc = main(["replay", str(path)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and f"corrupt record at offset {off}" in err, err


@pytest.mark.parametrize("length", [0xFFFF_FFFF, J.MAX_RECORD + 1, J.MAX_RECORD, 0])
def test_a_garbage_length_is_refused_without_a_large_allocation(tmp_path, length):
    path = tmp_path / "j.dsj"
    small_journal(path)
    data = bytearray(path.read_bytes())
    off, _ = frames(bytes(data))[2]
    struct.pack_into("<I", data, off, length)
    path.write_bytes(bytes(data))
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError, match=f"corrupt record at offset {off} \\(length {length}"):
            J.read_all(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, peak


def half_then_full(w):
    """os.write that writes half of a record of `w`'s journal, then finds the disk full."""
    real = os.write

    def write(fd, data):
        if fd != w.fd:
            return real(fd, data)
        real(fd, bytes(data)[: len(data) // 2])
        raise OSError(28, "No space left on device")

    return write


def test_a_failed_write_leaves_no_torn_record_behind(tmp_path, monkeypatch):
    path = tmp_path / "j.dsj"
    w = J.JournalWriter.create(path, header())
    w.write(J.RunBegin(0, 0))
    size = path.stat().st_size
    monkeypatch.setattr(J.os, "write", half_then_full(w))
    with pytest.raises(J.JournalError, match="No space left on device"):
        s = step(0)
        w.step(s.feedback, s.proposals, s.proposals[2])
    monkeypatch.undo()
    assert path.stat().st_size == size
    w.write(J.EpisodeBegin(0))
    w.close()
    assert J.read_all(path)[0] == [header(), J.RunBegin(0, 0), J.EpisodeBegin(0), J.Close(None)]


def test_a_torn_record_that_cannot_be_cut_stops_the_writer_so_it_stays_a_tail(tmp_path, monkeypatch):
    """The write fails half-way and so does the truncation: no record may follow the torn
    one (it would become a corrupt middle), so every later write, the close record
    included, is refused, and a reader cuts the torn tail."""
    path = tmp_path / "j.dsj"
    w = J.JournalWriter.create(path, header())
    w.write(J.RunBegin(0, 0))

    def no_cut(fd, size):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(J.os, "write", half_then_full(w))
    monkeypatch.setattr(J.os, "ftruncate", no_cut)
    with pytest.raises(J.JournalError, match="cannot write \\(No space left on device\\)"):
        w.write(J.EpisodeBegin(0))
    monkeypatch.undo()
    torn = path.stat().st_size
    with pytest.raises(J.JournalError, match="cannot cut a torn record \\(Input/output error\\)"):
        w.close()
    assert path.stat().st_size == torn  # nothing followed the torn record
    records, scan = J.read_all(path)
    assert records == [header(), J.RunBegin(0, 0)] and scan.torn


def test_a_journal_that_cannot_be_opened_for_appending_is_one_journal_error(tmp_path, monkeypatch):
    path = tmp_path / "j.dsj"
    J.JournalWriter.create(path, header()).close()
    real = os.open

    def read_only(p, flags, *args):
        if flags & os.O_WRONLY:
            raise OSError(30, "Read-only file system")
        return real(p, flags, *args)

    monkeypatch.setattr(J.os, "open", read_only)
    with pytest.raises(J.JournalError, match=f"journal {path}: cannot open for appending \\(Read-only file system\\)"):
        J.JournalWriter.open_append(path)


def test_the_header_records_the_code_and_a_journal_without_it_still_reads(tmp_path):
    path = tmp_path / "j.dsj"
    J.JournalWriter.create(path, J.Header("new", {}, 0)).close()
    got = J.read_all(path)[0][0]
    assert got.provenance == provenance() and set(got.provenance) >= {"dsarsa", "commit", "python", "numpy", "zenoh"}
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["j.dsj"]  # no temporary file left
    old = {
        "type": "header",
        "format": J.FORMAT,
        "run_id": "old",
        "config": {"world": "cliff"},
        "seed": 7,
        "results": None,
        "created": "2025-01-01T00:00:00Z",
    }  # written before the key
    path.write_bytes(J.frame(msgpack.packb(old)) + J.pack(J.RunBegin(0, 7)) + J.pack(J.Close(None)))
    recs, scan = J.read_all(path)
    assert (
        recs
        == [J.Header("old", {"world": "cliff"}, 7, None, "2025-01-01T00:00:00Z", None), J.RunBegin(0, 7), J.Close(None)]
        and scan.torn == 0
    )
    path.write_bytes(J.frame(msgpack.packb({**old, "provenance": ["dsarsa", "0.1.0"]})))
    with pytest.raises(ConfigError, match="offset 0 is whole but malformed .*provenance"):
        J.read_all(path)


def test_a_file_that_is_not_a_journal_is_one_line_and_exit_2(tmp_path, capsys):
    cases = {
        "missing": None,
        "empty": b"",
        "text": b"hello, world\n" * 10,
        "other format": J.frame(msgpack.packb({"type": "header", "format": "dsarsa-journal/9"})),
        "no header": J.pack(J.RunBegin(0, 0)) + J.pack(J.RunBegin(1, 1)),
    }
    for name, data in cases.items():
        path = tmp_path / f"{name}.dsj"
        if data is not None:
            path.write_bytes(data)
        rc = main(["replay", str(path)])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and err.startswith("dsarsa: error: "), (name, err)
    (tmp_path / "empty.run").mkdir()
    rc = main(["replay", str(tmp_path / "empty.run")])
    assert rc == 2 and "holds no journal.dsj" in capsys.readouterr().err


# -- replay ------------------------------------------------------------------------------


def journal_in_process(cfg, folder: Path, finish: bool = True):
    """What the master service journals, from the in-process runner's loop: the run
    folder `folder` gets journal.dsj, and OUT.json its results."""
    folder.mkdir()
    out = folder.with_suffix(".json")
    w = J.JournalWriter.create(folder / J.FILE_NAME, J.Header("inproc", cfg.to_dict(), cfg.seed, str(out)))
    outputs = []
    for r in range(cfg.runs):
        w.run(r, run_seed(cfg.seed, r))

        def watch(fb, proposals, chosen) -> None:
            if fb.step == 0:
                w.episode(fb.episode)
            w.step(fb, proposals, chosen)

        outputs.append(run_once(cfg, r, observers=[watch]))
        if finish:
            w.end(r, len(outputs[-1].record.predicted_delay), len(outputs[-1].record.episode_lengths))
    if finish:
        w.close()
    write_json(out, results(cfg, outputs))
    return out, outputs


def doctor_a_proposal(journal: Path) -> int:
    """Change the action of one proposal that was not chosen, with its CRC recomputed; its k."""
    data = journal.read_bytes()
    for off, payload in frames(data):
        rec = msgpack.unpackb(payload)
        if rec["type"] == "step" and rec["command"] and rec["fb"][1] > 50:
            chosen = rec["command"][1]
            i, p = next((i, p) for i, p in enumerate(rec["proposals"]) if p[0] != chosen)
            rec["proposals"][i][1] = (p[1] + 1) % 2
            new = J.frame(msgpack.packb(rec))
            journal.write_bytes(data[:off] + new + data[off + 8 + len(payload) :])
            return p[0]
    raise AssertionError("no step to doctor")


def test_replay_of_an_in_process_journal_equals_its_results_and_its_out_equals_run(tmp_path, capsys):
    cfg = config("--world", "wmaze", "--kmax", "3", "--episodes", "4", "--runs", "2")
    out, outputs = journal_in_process(cfg, tmp_path / "w.run")
    rc = main(["replay", str(tmp_path / "w.run"), "--out", str(tmp_path / "back.json")])
    text = capsys.readouterr().out
    assert rc == 0 and "results: equal to" in text and "2 of 2 run(s)" in text, text
    assert json.loads((tmp_path / "back.json").read_text()) == json.loads(out.read_text())


def test_replay_finds_a_doctored_proposal_and_a_doctored_results_file(tmp_path, capsys):
    cfg = config(*CLIFF)
    out, _ = journal_in_process(cfg, tmp_path / "c.run")
    data = json.loads(out.read_text())
    data["runs"][0]["step_rewards"][123] += 1
    out.write_text(json.dumps(data))
    rc = main(["replay", str(tmp_path / "c.run")])
    text = capsys.readouterr().out
    assert rc == 1 and "first difference: run 0 step_rewards[123]" in text, text
    data["runs"][0]["step_rewards"][123] -= 1
    out.write_text(json.dumps(data))
    k = doctor_a_proposal(tmp_path / "c.run" / J.FILE_NAME)
    rc = main(["replay", str(tmp_path / "c.run")])
    text = capsys.readouterr().out
    assert rc == 1 and "MISMATCH: run 0 episode 0 step " in text and f"slave {k} proposed" in text, text
    assert "results: equal" in text  # the master took what the journal says it took


def test_replay_warns_once_per_file_made_by_other_code_and_keeps_its_status(tmp_path, capsys):
    cfg = config(*CLIFF)
    out, _ = journal_in_process(cfg, tmp_path / "c.run")
    journal = tmp_path / "c.run" / J.FILE_NAME
    data = journal.read_bytes()
    _, payload = frames(data)[0]
    head = msgpack.unpackb(payload)
    head["provenance"] = {**head["provenance"], "numpy": "0.0.1", "commit": "abc"}
    journal.write_bytes(J.frame(msgpack.packb(head)) + data[8 + len(payload) :])
    here = provenance()
    results_data = json.loads(out.read_text())
    for recorded, want in [
        (here, None),
        (None, "(no code version recorded)"),
        ({**here, "zenoh": "0.9"}, f"(zenoh 0.9 recorded, {here['zenoh']} here)"),
    ]:
        results_data.pop("provenance", None)
        if recorded is not None:
            results_data["provenance"] = recorded
        out.write_text(json.dumps(results_data))
        rc = main(["replay", str(tmp_path / "c.run")])
        said = capsys.readouterr()
        assert rc == 0 and "results: equal to" in said.out, said
        lines = said.err.splitlines()
        assert lines[0] == (
            f"warning: journal {journal}: other code than this replay's (commit abc "
            f"recorded, {here['commit']} here; numpy 0.0.1 recorded, {here['numpy']} here)"
        )
        assert lines[1:] == (
            [] if want is None else [f"warning: results file {out}: other code than this replay's {want}"]
        ), lines
    results_data["runs"][0]["step_rewards"][5] += 1  # a difference still exits 1
    out.write_text(json.dumps(results_data))
    assert main(["replay", str(tmp_path / "c.run")]) == 1
    assert capsys.readouterr().err.count("warning: ") == 2


def test_replay_of_an_unfinished_run_compares_its_partial_run(tmp_path, capsys):
    cfg = config(*CLIFF)
    out, outputs = journal_in_process(cfg, tmp_path / "p.run", finish=False)
    partial = {**outputs[0].as_json(cfg), "participants": [[0, 400, [0, 1, 2, 3]]]}
    write_json(out, {**results(cfg, [None]), "partial_run": partial})
    rc = main(["replay", str(tmp_path / "p.run")])
    text = capsys.readouterr().out
    assert rc == 0 and "0 of 1 run(s) finished" in text and "no close record" in text, text
    partial["predicted_delay"][7] = 9
    write_json(out, {**results(cfg, [None]), "partial_run": partial})
    assert main(["replay", str(tmp_path / "p.run")]) == 1
    assert "partial run predicted_delay[7]" in capsys.readouterr().out


def test_a_bad_journal_flag_is_refused_before_any_process_starts(tmp_path, capsys):
    base = ["up", *CLIFF, "--out", str(tmp_path / "o.json")]
    assert main([*base, "--journal", str(tmp_path / "no" / "j.dsj")]) == 2
    assert "--journal folder" in capsys.readouterr().err
    assert main([*base, "--journal", str(tmp_path / "j.dsj"), "--no-journal"]) == 2
    assert "exclusive" in capsys.readouterr().err
    assert not (tmp_path / "o.run").exists()


# -- with a real `dsarsa up` ----------------------------------------------------------------


@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)  # its wait gives up on a stall (tests/conftest.py); this is for a hang elsewhere
def test_up_writes_a_journal_that_replays_to_its_results_and_to_run(tmp_path, capsys):
    out, run_dir = tmp_path / "out.json", tmp_path / "out.run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dsarsa.deploy.cli", "up", *CLIFF, "--out", str(out)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    said = Output(proc.stdout)
    try:
        wait_for(
            lambda: proc.poll() is not None and said.done,
            lambda: (said.chars, tree_bytes(run_dir, out)),
            what="`dsarsa up` to end",
            dump=said.text,
        )
    finally:
        if proc.poll() is None:
            stop(proc)
        pids = json.loads((run_dir / "pids.json").read_text()) if (run_dir / "pids.json").exists() else {}
        left = left_behind(pids)
        for p in left.values():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p, signal.SIGKILL)
    text = said.text()
    assert proc.returncode == 0, text
    assert not left, f"processes left behind after {GRACE:g} s: {describe(left)}\n{text}"
    assert f"journal: {run_dir / J.FILE_NAME}" in text

    rc = main(["replay", str(run_dir), "--out", str(tmp_path / "back.json")])
    said = capsys.readouterr().out
    assert rc == 0 and f"results: equal to {out}" in said and "participants" in said, said
    cfg = config(*CLIFF)
    back = json.loads((tmp_path / "back.json").read_text())
    want = results(cfg, [run_once(cfg, 0)])
    assert back == want  # what `dsarsa run` writes, value for value
    assert [{k: r[k] for k in STANDARD if k in r} for r in json.loads(out.read_text())["runs"]] == want["runs"]

    k = doctor_a_proposal(run_dir / J.FILE_NAME)
    rc = main(["replay", str(run_dir)])
    said = capsys.readouterr().out
    assert rc == 1 and f"slave {k} proposed" in said, said
