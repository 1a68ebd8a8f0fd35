"""The results file's schema: the resolved config, the code's provenance and every
finished run, as `dsarsa run` and the master service both write it."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from dsarsa.common.config import RunConfig
from dsarsa.common.fileio import atomic_write
from dsarsa.common.provenance import provenance
from dsarsa.master.outputs import RunOutput


def results(cfg: RunConfig, outputs: Sequence[RunOutput | None]) -> dict:
    """The results file: the resolved config, the code that ran, and every finished run
    ("incomplete" when some of the batch did not finish)."""
    runs = [r.as_json(cfg) for r in outputs if r is not None]
    out: dict = {"config": cfg.to_dict(), "provenance": provenance(), "runs": runs}
    if len(runs) < len(outputs):
        out["incomplete"] = True
    return out


def write_json(path: Path, payload: dict) -> None:
    """Write `payload` as one line of JSON, atomically (fileio.atomic_file)."""
    atomic_write(path, json.dumps(payload, separators=(",", ":")) + "\n")
