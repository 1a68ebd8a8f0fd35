"""The master's own settings (its run settings are the RunConfig): deadlines, resend,
demotion, the slave-loss rule, the journal and resume. Checked on construction."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from dsarsa.common.errors import require
from dsarsa.common.link import Latency

if TYPE_CHECKING:
    from pathlib import Path


@dataclass(frozen=True)
class MasterOptions:
    """The master's own settings (its run settings are the RunConfig)."""

    out: Path
    """Results file."""
    step_timeout: float = 2.0
    """Seconds to wait for the slaves' proposals of a step."""
    env_timeout: float = 10.0
    """Seconds with no awaited answer (every role present) after which the run stops; under
    wait with a journal the master waits on and asks for a router restart (Context.silent)."""
    ready_timeout: float = 60.0
    """Seconds to wait for the env and the slaves to be present."""
    link_latency: Latency = field(default_factory=Latency)
    """Hold each message on the master<->env link D ± J ms (seeded)."""
    progress_every: int = 500
    """Print a progress line every N steps."""
    demote_after: int = 3
    """Missed deadlines in a row after which a slave is no longer waited for."""
    resend_ms: float = 250.0
    """A step message whose answers have not all come within this many ms is sent again."""
    slave_timeout: float = 30.0
    """Under wait: seconds a present slave may be silent on one step before it is taken out
    as lost (dsarsa up then kills and restarts it, and it rejoins)."""
    rejoin_timeout: float = 60.0
    """Seconds a lost slave is waited for to rejoin (under wait) before the run goes on."""
    on_slave_loss: str = "wait"
    """wait: a present slave is waited for, however late (lock-step: results exact);
    skip: after --step-timeout it is left out of the step, and demoted (real time)."""
    journal: Path | None = None
    """Run journal to write (dsarsa.common.journal); None: no journal."""
    resume: bool = False
    """Continue the batch of the existing `journal`: rebuild from it, then have the env
    and the slaves rebuilt by replaying it to them."""

    def __post_init__(self) -> None:
        for name in ("step_timeout", "env_timeout", "ready_timeout"):
            v = getattr(self, name)
            require(v > 0 and v < float("inf"), f"--{name.replace('_', '-')} must be > 0 and finite, got {v}")
        require(self.progress_every >= 1, f"--progress-every must be >= 1, got {self.progress_every}")
        require(self.demote_after >= 1, f"--demote-after must be >= 1, got {self.demote_after}")
        require(
            self.resend_ms > 0 and self.resend_ms < float("inf"),
            f"--resend-ms must be > 0 and finite, got {self.resend_ms}",
        )
        require(
            self.slave_timeout > 0 and self.slave_timeout < float("inf"),
            f"--slave-timeout must be > 0 and finite, got {self.slave_timeout}",
        )
        require(
            self.rejoin_timeout > 0 and self.rejoin_timeout < float("inf"),
            f"--rejoin-timeout must be > 0 and finite, got {self.rejoin_timeout}",
        )
        require(
            self.on_slave_loss in ("wait", "skip"), f"--on-slave-loss must be wait or skip, got {self.on_slave_loss!r}"
        )
