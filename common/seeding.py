"""Per-component random Generators, derived from a run's seed and the component's identity.

A component's stream depends only on (run seed, component, k), never on which process it
runs in or how many other components exist, so the same seed gives the same run in one
process or in many.
"""

from __future__ import annotations

import numpy as np

WORLD, DELAY_LINE, MASTER, SLAVE, LINK, WARM_UP = 1, 2, 3, 4, 5, 6
_NAMES = {"world": WORLD, "delay": DELAY_LINE, "master": MASTER, "slave": SLAVE, "link": LINK, "warm-up": WARM_UP}


def run_seed(root_seed: int, run: int) -> int:
    """Run r of a batch uses root seed + r, so `--seed <that> --runs 1` reproduces it."""
    return root_seed + run


def generator(seed: int, component: str, k: int = 0) -> np.random.Generator:
    """The Generator owned by `component` ('world', 'delay', 'master', 'slave', 'link', or
    'warm-up': a throwaway learner's, whose draws reach nothing)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(_NAMES[component], k))))
