"""The run journal: every step the master decided, appended to one file (docs/JOURNAL.md).

A journal is a sequence of self-delimiting records. Each record is

    length   4 bytes, little-endian unsigned: the payload's size, 1 .. MAX_RECORD
    crc      4 bytes, little-endian unsigned: zlib.crc32 of the payload
    payload  `length` bytes: one msgpack map with a "type" key

The first record is the header (format FORMAT, the run id, the resolved config, the root
seed, the results file, the code that wrote it); then, per run of the batch, a "run" record (run index, run seed),
an "episode" record at each episode's start, one "step" record per Feedback the master
sent (all the Feedback's fields, the proposals it took, the command it chose; the slaves
that took part are the ks of those proposals) and an "end" record once the run is in the
results; a "close" record ends a journal whose master stopped in order. Within version 1
records may gain keys and new types may appear, and a reader ignores what it does not know;
any other change is a new format name.

What survives what (the writer's policy):

* A process crash (kill -9 of the master, at any point) loses nothing: each record is
  handed to the kernel by one os.write, with no buffering in this process, and the
  record of a step is written before that step's command is published. Whatever the env
  or a slave acted on is in the journal once the master is gone.
* A power cut (or a kernel crash) loses at most the records written since the last
  fsync: the writer fsyncs the header, every run's start and end, the close, and any
  record written SYNC_EVERY seconds or more after the previous fsync, so that is the
  last second or so of steps. The file may then end in a torn or zero-filled tail, which
  the reader cuts back to the last whole record.

Reading: a record that is not whole (too short for its header, a length out of range or
beyond the end of the file, a bad checksum) is a *torn tail* if no whole record starts
after it and what follows it is at most one record's worth of bytes, then zeros (a write
cut short, or the unsynced end of a file after a power cut); `open_append` truncates the
file back to the last whole record and reports what it cut, and `read` stops there and
reports it. Otherwise the file is damaged in its middle: both refuse it with a
ConfigError naming the offset, and leave it as it is. The first record is never torn
(`create` renames a journal into place once its header is whole and synced), so a bad one
there means the file is not a journal. A length is checked against MAX_RECORD and the
file's size before anything is read, so a garbage length cannot make the reader allocate
more than one record's worth.
"""

from __future__ import annotations

import mmap
import os
import re
import struct
import time
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

from dsarsa.common.errors import ConfigError
from dsarsa.common.fileio import atomic_write
from dsarsa.common.messages import NO_ACK, Command, Feedback, Proposal
from dsarsa.common.provenance import provenance

FORMAT = "dsarsa-journal/1"
"""The format's name and version, the header's "format"."""
FILE_NAME = "journal.dsj"
"""The journal's name in a run folder."""
MAX_RECORD = 16 << 20
"""The largest payload a record may have (16 MiB)."""
SYNC_EVERY = 1.0
"""Seconds after an fsync from which the next record written is fsynced too."""

_HEAD = struct.Struct("<II")
_NOT_ZERO = re.compile(rb"[^\x00]")


# -- the records ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Header:
    """The first record: what the batch is."""

    run_id: str
    config: dict
    """RunConfig.to_dict() of the resolved config."""
    seed: int
    """The root seed (run r uses run_seed(seed, r))."""
    results: str | None = None
    """The results file the master writes (absolute path), if any."""
    created: str = ""
    """When the journal was made (UTC, ISO 8601), for people."""
    provenance: dict | None = field(default_factory=provenance)
    """The code that wrote the journal (dsarsa.common.provenance: version, commit, Python,
    numpy, zenoh); this process's by default, None when read from a journal without one."""


@dataclass(frozen=True)
class RunBegin:
    run: int
    seed: int


@dataclass(frozen=True)
class EpisodeBegin:
    episode: int


@dataclass(frozen=True)
class Step:
    """One Feedback sent, the proposals taken for it and the command chosen (None after an
    episode's last Feedback, which gets no proposals)."""

    feedback: Feedback
    proposals: list[Proposal]
    command: Command | None
    chosen: int | None
    """The k of the chosen proposal (the predicted delay), None with no command."""

    @property
    def participants(self) -> list[int]:
        """The slaves that took part in this step's choice."""
        return [p.k for p in self.proposals]


@dataclass(frozen=True)
class RunEnd:
    run: int
    steps: int
    episodes: int


@dataclass(frozen=True)
class Close:
    error: str | None


Record = Header | RunBegin | EpisodeBegin | Step | RunEnd | Close


def _int(v) -> int:
    if type(v) is not int:
        raise TypeError(f"expected an int, got {type(v).__name__}")
    return v


def _num(v) -> float:
    if type(v) not in (int, float):
        raise TypeError(f"expected a number, got {type(v).__name__}")
    return v


def _bool(v) -> bool:
    if type(v) is not bool:
        raise TypeError(f"expected a bool, got {type(v).__name__}")
    return v


def _ack(v, step: int) -> int:
    if not 0 <= _int(v) < step:
        raise ValueError(f"ack {v} at step {step}: not a step before it")
    return v


def _step(d: dict) -> Step:
    e, n, a, r, s, done, trunc, *ack = d["fb"]
    if len(ack) > 1:
        raise ValueError(f"a Feedback of {len(d['fb'])} fields, not 7 or 8")
    n = _int(n)
    fb = Feedback(_int(e), n, _int(a), _num(r), _int(s), _bool(done), _bool(trunc), _ack(ack[0], n) if ack else NO_ACK)
    proposals = [Proposal(fb.episode, fb.step, _int(k), _int(pa), _num(c)) for k, pa, c in d["proposals"]]
    cmd = d["command"]
    if cmd is None:
        return Step(fb, proposals, None, None)
    action, k = cmd
    return Step(fb, proposals, Command(fb.episode, fb.step, _int(action)), _int(k))


def _typed(d) -> Record | None:
    """The record of a payload's map (None: a type this reader does not know)."""
    if not isinstance(d, dict) or not isinstance(d.get("type"), str):
        raise TypeError("not a map with a 'type'")
    kind = d["type"]
    if kind == "step":
        return _step(d)
    if kind == "header":
        if d.get("format") != FORMAT:
            raise ConfigError(f"format {str(d.get('format'))[:60]!r}, and this dsarsa reads {FORMAT!r}")
        if not isinstance(d["run_id"], str) or not isinstance(d["config"], dict):
            raise TypeError("run_id or config of the wrong type")
        results = d.get("results")
        if results is not None and not isinstance(results, str):
            raise TypeError("results is not a string")
        made_by = d.get("provenance")
        if made_by is not None and not (
            isinstance(made_by, dict)
            and all(isinstance(k, str) and (v is None or isinstance(v, str)) for k, v in made_by.items())
        ):
            raise TypeError("provenance is not a map of names to strings")
        return Header(d["run_id"], d["config"], _int(d["seed"]), results, str(d.get("created", "")), made_by)
    if kind == "run":
        return RunBegin(_int(d["run"]), _int(d["seed"]))
    if kind == "episode":
        return EpisodeBegin(_int(d["episode"]))
    if kind == "end":
        return RunEnd(_int(d["run"]), _int(d["steps"]), _int(d["episodes"]))
    if kind == "close":
        err = d.get("error")
        return Close(err if isinstance(err, str) else None)
    return None


def _payload(rec: Record) -> dict:
    """The msgpack map of a record (step records are written by JournalWriter.step)."""
    if isinstance(rec, Header):
        return {
            "type": "header",
            "format": FORMAT,
            "run_id": rec.run_id,
            "config": rec.config,
            "seed": rec.seed,
            "results": rec.results,
            "created": rec.created,
            "provenance": rec.provenance,
        }
    if isinstance(rec, RunBegin):
        return {"type": "run", "run": rec.run, "seed": rec.seed}
    if isinstance(rec, EpisodeBegin):
        return {"type": "episode", "episode": rec.episode}
    if isinstance(rec, RunEnd):
        return {"type": "end", "run": rec.run, "steps": rec.steps, "episodes": rec.episodes}
    if isinstance(rec, Close):
        return {"type": "close", "error": rec.error}
    if isinstance(rec, Step):
        return _step_map(rec.feedback, rec.proposals, None if rec.command is None else (rec.command.action, rec.chosen))
    raise TypeError(f"not a journal record: {rec!r}")


def _step_map(fb: Feedback, proposals: Sequence[Proposal], command) -> dict:
    entry = [fb.episode, fb.step, fb.action, fb.reward, fb.state, fb.done, fb.truncated]
    if fb.ack != NO_ACK:  # the ack, an 8th field, only when the Feedback has one
        entry.append(fb.ack)
    return {
        "type": "step",
        "fb": entry,
        "proposals": [[p.k, p.action, p.confidence] for p in proposals],
        "command": None if command is None else list(command),
    }


def frame(payload: bytes) -> bytes:
    """One record's bytes: length, CRC32, payload."""
    return _HEAD.pack(len(payload), zlib.crc32(payload)) + payload


def pack(rec: Record) -> bytes:
    """One record, framed."""
    return frame(msgpack.packb(_payload(rec), use_bin_type=True))


# -- reading --------------------------------------------------------------------------------


@dataclass
class Scan:
    """What reading a journal found besides its records."""

    path: Path
    end: int = 0
    """Offset just past the last whole record."""
    size: int = 0
    """The file's size when read."""
    why: str = ""
    """Why the bytes after `end` are not a record (empty: there are none)."""

    @property
    def torn(self) -> int:
        """Bytes of torn tail after the last whole record."""
        return self.size - self.end

    def describe(self) -> str:
        return (
            f"journal {self.path}: torn tail of {self.torn} byte(s) at offset {self.end} "
            f"({self.why}), after the last whole record"
        )


def _whole_record_at(mm, pos: int, size: int) -> bool:
    if pos + _HEAD.size >= size:
        return False
    length, crc = _HEAD.unpack_from(mm, pos)
    return (
        1 <= length <= MAX_RECORD
        and pos + _HEAD.size + length <= size
        and zlib.crc32(mm[pos + _HEAD.size : pos + _HEAD.size + length]) == crc
    )


def _damage_after(fd: int, off: int, size: int) -> str | None:
    """Why the bad record at `off` is not a torn tail, or None if it is one: a whole record
    (in range, in the file, its CRC right) starts after it, or more than one record's
    worth of bytes that are not zero follows it. Runs of zero bytes are skipped fast, and
    the search for a record start is bounded by one record's length."""
    if off + 1 + _HEAD.size >= size:
        return None
    window = min(size, off + _HEAD.size + MAX_RECORD + 1)  # the next record starts before this
    with mmap.mmap(fd, size, access=mmap.ACCESS_READ) as mm:
        pos = off + 1
        while pos < window and pos + _HEAD.size < size:
            if mm[pos : pos + 4] == b"\0\0\0\0":
                m = _NOT_ZERO.search(mm, pos)
                if m is None:
                    return None
                pos = max(pos + 1, m.start() - 3)
                continue
            if _whole_record_at(mm, pos, size):
                return f"with a whole record after it at offset {pos}"
            pos += 1
        if window < size and _NOT_ZERO.search(mm, window) is not None:
            return f"with more than one record's worth of data after it ({size - off} bytes)"
    return None


def _frames(f, scan: Scan) -> Iterator[tuple[int, bytes]]:
    """(offset, payload) of each whole record; at the first bad one, a ConfigError if a
    whole record follows it (a corrupt middle), else the end (a torn tail, in `scan`)."""
    size = scan.size
    off = 0
    while off < size:
        head = f.read(_HEAD.size)
        why = ""
        if len(head) < _HEAD.size:
            why = f"{len(head)} of the {_HEAD.size} header bytes"
        else:
            length, crc = _HEAD.unpack(head)
            if not 1 <= length <= MAX_RECORD:
                why = f"length {length} out of range 1..{MAX_RECORD}"
            elif off + _HEAD.size + length > size:
                why = f"length {length}, {size - off - _HEAD.size} byte(s) left in the file"
            else:
                payload = f.read(length)
                if len(payload) != length:
                    why = f"{len(payload)} of {length} payload bytes"
                elif zlib.crc32(payload) != crc:
                    why = "bad checksum"
        if why:
            if off == 0:  # create() renames a journal only once its header is whole
                raise ConfigError(f"journal {scan.path}: not a {FORMAT} journal (its first record is not whole: {why})")
            damage = _damage_after(f.fileno(), off, size)
            if damage is not None:
                raise ConfigError(
                    f"journal {scan.path}: corrupt record at offset {off} ({why}), "
                    f"{damage}: the file is damaged in the middle, refusing it"
                )
            scan.why = why
            break
        yield off, payload
        off += _HEAD.size + length
    scan.end = off


def _decode(path: Path, off: int, payload: bytes) -> Record | None:
    try:
        return _typed(msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True))
    except ConfigError as exc:
        raise ConfigError(f"journal {path}: record at offset {off}: {exc}") from None
    except (ValueError, TypeError, KeyError, msgpack.UnpackException) as exc:
        raise ConfigError(
            f"journal {path}: record at offset {off} is whole but malformed ({type(exc).__name__}: {str(exc)[:80]})"
        ) from None


def read(path: str | Path, scan: Scan | None = None) -> Iterator[Record]:
    """The records of a journal, the header first (unknown record types skipped). A torn
    tail ends the iteration (described in `scan`, if given); a corrupt middle, a missing
    or foreign header, or a file that cannot be read is a ConfigError."""
    path = Path(path)
    scan = scan if scan is not None else Scan(path)
    scan.path = path
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise ConfigError(f"journal {path}: cannot read ({exc.strerror or exc})") from None
    with f:
        try:
            scan.size = os.fstat(f.fileno()).st_size
        except OSError as exc:
            raise ConfigError(f"journal {path}: cannot read ({exc.strerror or exc})") from None
        first = True
        for off, payload in _frames(f, scan):
            rec = _decode(path, off, payload)
            if first and not isinstance(rec, Header):
                raise ConfigError(f"journal {path}: not a {FORMAT} journal (its first record is not a header)")
            first = False
            if rec is not None:
                yield rec
        if first:
            raise ConfigError(
                f"journal {path}: no header record ({'empty file' if scan.size == 0 else scan.describe()})"
            )


def read_all(path: str | Path) -> tuple[list[Record], Scan]:
    scan = Scan(Path(path))
    return list(read(path, scan)), scan


# -- writing --------------------------------------------------------------------------------


@dataclass
class Recovery:
    """What open_append found in an existing journal."""

    records: list = field(default_factory=list)
    cut: int = 0
    """Bytes of torn tail cut off (0: the file ended in a whole record)."""
    note: str = ""
    """The torn tail's description, empty if none."""


class JournalError(Exception):
    """The journal cannot be written (a full disk, a lost device); the message says which."""


class JournalWriter:
    """Appends records to a journal, one os.write each, and fsyncs by the policy above.

    A failed write (a full disk) truncates the file back to its last whole record and
    raises JournalError: the journal never holds a torn record while its writer lives.
    When even that truncation fails, the writer writes nothing more (each write raises
    JournalError), so the torn tail stays a tail, which a reader cuts.
    """

    def __init__(self, fd: int, path: Path, size: int, sync_every: float = SYNC_EVERY):
        self.fd, self.path, self.size = fd, path, size
        self.sync_every = sync_every
        self.broken: str | None = None  # why the writer writes no more
        self._packb = msgpack.Packer(use_bin_type=True).pack
        self._synced = time.monotonic()

    @classmethod
    def create(cls, path: str | Path, header: Header, sync_every: float = SYNC_EVERY) -> JournalWriter:
        """A new journal holding `header`, made whole and synced under a temporary name and
        then renamed over `path` (an older journal there is replaced), open for appending."""
        path = Path(path)
        data = pack(header)
        atomic_write(path, data, 0o600, durable=True)
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CLOEXEC)
        return cls(fd, path, len(data), sync_every)

    @classmethod
    def open_append(cls, path: str | Path, sync_every: float = SYNC_EVERY) -> tuple[JournalWriter, Recovery]:
        """An existing journal, for appending: its records are read (a corrupt middle is a
        ConfigError and the file is left as it is) and a torn tail is truncated away."""
        path = Path(path)
        try:
            records, scan = read_all(path)
            rec = Recovery(records)
            fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CLOEXEC)
        except OSError as exc:  # unreadable, read-only, gone
            raise JournalError(f"journal {path}: cannot open for appending ({exc.strerror or exc})") from None
        try:
            if scan.torn:
                rec.cut, rec.note = scan.torn, scan.describe()
                os.ftruncate(fd, scan.end)
                os.fsync(fd)
        except OSError as exc:
            os.close(fd)
            raise JournalError(f"journal {path}: cannot cut its torn tail ({exc.strerror or exc})") from None
        except BaseException:
            os.close(fd)
            raise
        return cls(fd, path, scan.end, sync_every), rec

    def _append(self, payload: bytes, sync: bool = False) -> None:
        if self.broken is not None:
            raise JournalError(self.broken)
        data = _HEAD.pack(len(payload), zlib.crc32(payload)) + payload
        start, end = self.size, self.size + len(data)
        try:
            n = os.write(self.fd, data)
            while n < len(data):  # a regular file writes all of it, but for a full disk
                n += os.write(self.fd, memoryview(data)[n:])
        except BaseException as exc:  # never leave a torn record behind a live writer
            try:
                if os.fstat(self.fd).st_size == end:
                    self.size = end  # whole, then interrupted (SIGTERM): it stays
                else:
                    os.ftruncate(self.fd, start)
            except OSError as cut:  # a torn record may stay: no record may follow it
                self.broken = f"journal {self.path}: cannot cut a torn record ({cut.strerror or cut})"
            if isinstance(exc, OSError):
                raise JournalError(f"journal {self.path}: cannot write ({exc.strerror or exc})") from exc
            raise
        self.size = end
        if sync or time.monotonic() - self._synced >= self.sync_every:
            try:
                os.fsync(self.fd)
            except OSError as exc:
                raise JournalError(f"journal {self.path}: cannot fsync ({exc.strerror or exc})") from exc
            self._synced = time.monotonic()

    def write(self, rec: Record) -> None:
        """Any record; run starts and ends and the close are fsynced."""
        self._append(self._packb(_payload(rec)), isinstance(rec, (Header, RunBegin, RunEnd, Close)))

    def run(self, run: int, seed: int) -> None:
        self.write(RunBegin(run, seed))

    def episode(self, episode: int) -> None:
        self.write(EpisodeBegin(episode))

    def step(self, fb: Feedback, proposals: Sequence[Proposal], chosen: Proposal | None) -> None:
        """The MasterLoop observer: one step record per Feedback, after its decision."""
        self._append(self._packb(_step_map(fb, proposals, None if chosen is None else (chosen.action, chosen.k))))

    def end(self, run: int, steps: int, episodes: int) -> None:
        self.write(RunEnd(run, steps, episodes))

    def abandon(self) -> None:
        """The file closed with no close record (a writer that will not be used)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def close(self, error: str | None = None) -> None:
        """The close record, then the file (closed even if the record cannot be written;
        the JournalError is raised then)."""
        if self.fd < 0:
            return
        try:
            self.write(Close(error))
        finally:
            os.close(self.fd)
            self.fd = -1
