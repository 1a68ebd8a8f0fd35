"""`dsarsa master`: the zenoh shell around the master protocol (dsarsa.master.protocol).

It moves bytes and time only: each message or liveliness change from the bus goes into
the protocol with the time it came, the protocol's messages go out, its events go to the
log and its lines to stdout (where dsarsa up reads them), and the results file is written
after every finished run and at the end.
"""

from __future__ import annotations

import signal
import sys
import time
from functools import partial

from dsarsa.common.config import RunConfig
from dsarsa.common.errors import ConfigError
from dsarsa.common.fileio import RESUME_MARK, say
from dsarsa.common.journal import Header, JournalError, JournalWriter
from dsarsa.common.protocols import Spaces
from dsarsa.common.transport import DropLog, Inbox, Link, Outbox, declare_token, open_session, role_logger
from dsarsa.common.wire import Keys
from dsarsa.master.options import MasterOptions
from dsarsa.master.protocol import MasterProtocol, Resumed
from dsarsa.master.replay import DeriveEnv, run_streams
from dsarsa.master.results import results, write_json
from dsarsa.master.resume import resume

log = role_logger("master")


class ResultsError(Exception):
    """The results file cannot be written (a full disk, a read-only folder); the message
    names the file and the reason."""


def write_results(cfg: RunConfig, path, proto: MasterProtocol) -> dict:
    """The results of the batch so far, written atomically to `path` (nothing is left
    behind when the write fails: ResultsError)."""
    data = results(cfg, proto.outputs + [None] * (cfg.runs - len(proto.outputs)))
    for run, extra in zip(data["runs"], proto.extras):
        run.update(extra)
    data["distributed"] = proto.summary()
    if proto.partial is not None:
        data["partial_run"] = proto.partial
    try:
        write_json(path, data)
    except OSError as exc:
        raise ResultsError(f"cannot write the results to {path} ({exc.strerror or exc})") from None
    return data


class Stdout:
    """The protocol's lines on stdout (a pipe to dsarsa up); the log once it is closed."""

    def __init__(self):
        self.open = True

    def __call__(self, line: str) -> None:
        if self.open:
            try:
                print(line, flush=True)
                return
            except (BrokenPipeError, OSError):  # the reader (dsarsa up) is gone: log only
                self.open = False
                log.warning("stdout is closed: progress goes to this log only")
        log.info("%s", line)


def drive(proto: MasterProtocol, inbox: Inbox, out: Outbox, on_run, stdout: Stdout, clock=time.monotonic) -> None:
    """Feed the protocol from the bus until it is done: Ctrl-C or SIGTERM stops the roles
    and ends it (a second one ends it at once), and so does a failed journal write or a
    fault of the master's own code (logged with its traceback)."""
    events, outputs = proto.ctx.events, proto.outputs
    take, put, get, receive = proto.take, out.put, inbox.get, proto.receive
    written = len(outputs)
    interrupted = False
    while True:
        try:
            for key, payload in take():
                put(key, payload)
            if events.fresh or events.notes or events.lines:
                for text in events.fresh:
                    log.warning("%s", text)
                for text in events.notes:
                    log.info("%s", text)
                for line in events.lines:
                    stdout(line)
                events.fresh.clear()
                events.notes.clear()
                events.lines.clear()
            if len(outputs) != written:
                written = len(outputs)
                on_run()
            if proto.done:
                return
            item = get(proto.deadline)
            if item is None:
                proto.tick(clock())
            elif item.alive is None:
                receive(item.key, item.payload, clock())
            else:
                proto.alive(item.key, item.alive, clock())
        except KeyboardInterrupt:
            if interrupted:
                return
            interrupted = True
            proto.abort("interrupted (SIGINT/SIGTERM)", clock())
        except (JournalError, ResultsError) as exc:  # a failed write: the batch ends, with what it gathered
            proto.abort(str(exc), clock())
        except Exception as exc:  # a fault of the master itself: logged, and the roles stopped
            if proto.ctx.stopping:
                raise
            log.exception("internal error")
            proto.abort(f"internal error: {type(exc).__name__}: {exc}", clock())


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def serve(
    cfg: RunConfig, spaces: Spaces, opts: MasterOptions, run_id: str, link: Link, env_replay: DeriveEnv | None = None
) -> int:
    """Run the batch of `cfg`, in a world of `spaces`, as the master of run `run_id`; write
    opts.out; exit status. `env_replay` re-derives a finished run's env measurements when
    the master resumes (opts.resume needs it)."""
    path = opts.out
    keys = Keys(run_id)
    journal = resumed = None
    if opts.resume:
        if env_replay is None:
            raise ConfigError("--resume: the master needs the env's replay to resume")
        journal, folded, outputs, extras = resume(cfg, opts, run_id, env_replay)
        resumed = Resumed(outputs, extras, folded.run, folded.loop, folded.request, folded.parts)
    elif opts.journal is not None:
        header = Header(
            run_id, cfg.to_dict(), cfg.seed, str(path.resolve()), time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        )
        try:
            journal = JournalWriter.create(opts.journal, header)
        except OSError as exc:
            raise ConfigError(f"--journal {str(opts.journal)!r} cannot be written ({exc.strerror or exc})") from None
    streams = partial(run_streams, opts.journal) if opts.journal is not None else None
    proto = MasterProtocol(cfg, spaces, keys, opts, DropLog(log), journal, streams, resumed)
    signal.signal(signal.SIGTERM, _interrupt)
    with open_session(link) as session:
        inbox, out = Inbox(session, keys.to_master, keys.wake("master")), Outbox(session)
        inbox.watch(keys.alive_any)
        token = declare_token(session, keys.alive_master)
        try:
            proto.begin(time.monotonic())
            drive(proto, inbox, out, lambda: write_results(cfg, path, proto), Stdout())
        finally:
            unwritten = unclosed = None
            try:
                write_results(cfg, path, proto)
            except ResultsError as exc:
                unwritten = str(exc)
            if journal is not None:
                try:
                    journal.close(proto.error)
                except JournalError as exc:
                    log.error("%s", exc)
                    unclosed = str(exc)
            token.undeclare()
            inbox.close()
            out.close()
    return ending(proto, path, opts.journal, unwritten, unclosed)


def ending(proto: MasterProtocol, path, journal, unwritten: str | None, unclosed: str | None = None) -> int:
    """The master's last line on stderr and its exit status: 0 done, 130 interrupted, 1
    an error. When the results could not be written (`unwritten`), the line says so and
    how to resume from the journal, which holds every step up to the failure. A journal
    whose close record could not be written (`unclosed`) is an error too; its records
    before it stay whole."""
    n, error = len(proto.outputs), proto.error
    if unclosed is not None and unwritten is None and error is None:
        last_words(f"dsarsa master: error: {unclosed}; the batch is done and its results are whole in {path}")
        return 1
    if unclosed is not None and error is not None and unclosed != error:
        error = f"{error}; {unclosed}"
    if unwritten is not None:
        again = f"{RESUME_MARK}dsarsa up --resume (the journal {journal} holds the batch)" if journal else ""
        why = unwritten if error in (None, unwritten) else f"{error}; {unwritten}"
        last_words(f"dsarsa master: error: {why}{again}")
        return 1
    if error is None:
        return 0
    if error.startswith("interrupted"):
        last_words(f"dsarsa master: interrupted; wrote {n} finished run(s) and the partial one to {path}")
        return 130
    again = f"{RESUME_MARK}dsarsa up --resume" if journal else ""
    last_words(f"dsarsa master: error: {error}; wrote {n} finished run(s) to {path}{again}")
    return 1


def last_words(line: str) -> None:
    """The master's last line: on stderr (its log under dsarsa up), and on stdout when that
    is not a terminal (dsarsa up's pipe), so that dsarsa up has it even when the log's disk
    is full."""
    say(line)
    try:
        if not sys.stdout.isatty():
            print(line, flush=True)
    except (OSError, ValueError):  # the reader is gone, or stdout is closed
        pass
