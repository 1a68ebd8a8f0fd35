"""The names of the roles on the bus and of the slaves a slave process hosts.

A name is the common name of a role's certificate and the subject the router's policy
grants keys to: router, env, master, slave-K (one slave), or slaves-LO-HI (a group: the
slaves LO, LO+1, ..., HI in one process). `--k` of `dsarsa slave` takes K or LO-HI.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from dsarsa.common.errors import require

MAX_K = 1024
"""The largest k a slave's name may carry."""

_SLAVES = re.compile(r"(\d{1,5})(?:-(\d{1,5}))?")
_NAME = re.compile(r"slave-(\d{1,5})|slaves-(\d{1,5})-(\d{1,5})")


def _in_range(lo: int, hi: int | None) -> bool:
    return lo <= MAX_K and (hi is None or lo < hi <= MAX_K)


def parse_slaves(text: str, flag: str = "--k") -> tuple[int, ...]:
    """The ks of `K` (one slave) or `LO-HI` (the group LO..HI, LO < HI), every k in
    [0, MAX_K]."""
    m = _SLAVES.fullmatch(text)
    lo, hi = (int(m[1]), None if m[2] is None else int(m[2])) if m else (0, None)
    require(
        m is not None and _in_range(lo, hi),
        f"{flag} must be K or LO-HI (a group of consecutive slaves, LO < HI), every k in [0, {MAX_K}], got {text!r}",
    )
    return (lo,) if hi is None else tuple(range(lo, hi + 1))


def slaves_name(ks: Sequence[int]) -> str:
    """The name of the process hosting the slaves `ks`: slave-K for one, slaves-LO-HI for
    consecutive ks LO..HI."""
    ks = tuple(ks)
    require(len(ks) > 0, "a slave process hosts at least one slave, got none")
    require(
        ks == tuple(range(ks[0], ks[0] + len(ks))) and _in_range(ks[0], ks[-1] if len(ks) > 1 else None),
        f"a slave process hosts consecutive ks in [0, {MAX_K}], in order, got {list(ks)}",
    )
    return f"slave-{ks[0]}" if len(ks) == 1 else f"slaves-{ks[0]}-{ks[-1]}"


def slaves_of(name: str) -> tuple[int, ...] | None:
    """The ks of a slave process's name (slave-K or slaves-LO-HI, as slaves_name writes
    it), or None when `name` is no such name."""
    m = _NAME.fullmatch(name)
    if m is None:
        return None
    lo, hi = (int(m[1]), None) if m[1] is not None else (int(m[2]), int(m[3]))
    ks = (lo,) if hi is None else tuple(range(lo, hi + 1))
    return ks if _in_range(lo, hi) and slaves_name(ks) == name else None
