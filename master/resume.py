"""Resuming a batch from its journal: the journal cut back to its last whole record, its
runs re-derived, and what was measured live taken from the results file."""

from __future__ import annotations

import json
import logging

from dsarsa.common.config import RunConfig
from dsarsa.common.errors import ConfigError, require
from dsarsa.common.journal import JournalError, JournalWriter
from dsarsa.master.options import MasterOptions
from dsarsa.master.outputs import experienced
from dsarsa.master.replay import STANDARD, DeriveEnv, Replayer

log = logging.getLogger("dsarsa.master")  # the master service's logger


def resume(cfg: RunConfig, opts: MasterOptions, run_id: str, env_replay: DeriveEnv):
    """(journal writer, its fold, finished outputs, their extras) to continue the batch of
    the journal at opts.journal. A torn tail is cut; a journal of another run or config is
    refused. The finished runs are re-derived (the env's measurements by replaying its
    requests); what was measured live and cannot be re-derived (timings, drop counts) is
    taken from the results file when it holds that run."""
    if opts.journal is None or not opts.journal.is_file():
        raise ConfigError(f"--resume: no journal at {opts.journal} to resume from")
    try:
        journal, recovery = JournalWriter.open_append(opts.journal)
    except JournalError as exc:
        raise ConfigError(f"--resume: {exc}") from None
    if recovery.cut:
        log.warning("%s: cut", recovery.note)
    try:
        folded = Replayer(opts.journal, env_replay=env_replay)
        folded.feed(recovery.records)
        head = folded.out.header
        assert head is not None, "read() yields the header first"
        require(head.run_id == run_id, f"--resume: the journal is of run {head.run_id}, not {run_id}")
        require(
            head.config == cfg.to_dict(),
            "--resume: the journal's config is not this run's (resume with the flags the run was started with)",
        )
    except BaseException:
        journal.abandon()
        raise
    old = []
    try:
        data = json.loads(opts.out.read_text())
        if data.get("distributed", {}).get("run_id") == run_id:
            old = data.get("runs", [])
    except (OSError, ValueError, AttributeError):
        pass
    extras = []
    for i, (output, parts, (lags, cs, ap)) in enumerate(
        zip(folded.out.outputs, folded.out.participants, folded.out.env)
    ):
        live = old[i] if i < len(old) and isinstance(old[i], dict) and old[i].get("seed") == output.record.seed else {}
        extra = {k: v for k, v in live.items() if k not in STANDARD}
        extra.update(
            {
                "participants": parts,
                "env_lags": lags,
                "experienced_delay": experienced(lags, cs, ap),
                "command_steps": cs,
                "applied_steps": ap,
            }
        )
        extras.append(extra)
    n = len(folded.out.outputs)
    at = (
        f", run {folded.run} at step {folded.core.steps}" if folded.loop is not None and folded.core is not None else ""
    )
    log.info("resuming: %d finished run(s)%s", n, at)
    return journal, folded, list(folded.out.outputs), extras
