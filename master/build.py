"""The master role's builder: a resolved RunConfig and a run's seed become its MasterCore
(with the master's own Generator, for ties) and Algorithm 2's loop around it."""

from __future__ import annotations

from collections.abc import Sequence

from dsarsa.common.config import RunConfig
from dsarsa.common.seeding import generator
from dsarsa.master.core import MasterCore
from dsarsa.master.loop import MasterLoop, Observer


def build_master(cfg: RunConfig, seed: int) -> MasterCore:
    return MasterCore(seed, generator(seed, "master"))


def build_loop(cfg: RunConfig, master: MasterCore, observers: Sequence[Observer] = ()) -> MasterLoop:
    """The loop over cfg's budget (episodes, or steps)."""
    return MasterLoop(master, cfg.episodes, cfg.steps, observers)
