"""The kernel of slave/kernel.py compiled by numba: the same source, in compiled mode.

Each function of the kernel is rebuilt with globals in which its callees are the compiled
forms, then handed to `numba.njit` (no fast-math: the same IEEE-754 operations in the same
order as the interpreted form). Machine code is cached beside the source, or where numba's
user-wide cache lives; where no cache can be written (a read-only install and home) the
kernel is compiled in memory for the process instead, which costs seconds, not a failure.

`load()` returns the compiled kernel, or None where numba cannot be imported; the bank
then runs the interpreted form and says so once.
"""

from __future__ import annotations

import types
import warnings
from functools import cache

from dsarsa.slave import kernel

#: The kernel's functions, callees first.
FUNCTIONS = (
    "_slot",
    "count_of",
    "rehash",
    "compact",
    "select",
    "_traces",
    "_add_q",
    "_learn",
    "_terminal",
    "predict",
    "observe",
)


@cache
def load() -> types.SimpleNamespace | None:
    """The compiled kernel (compiled or loaded from the cache on first call of each)."""
    try:
        import numba
    except ImportError as exc:
        warnings.warn(f"numba is not importable ({exc}): the learner runs interpreted, about 30x slower", stacklevel=2)
        return None
    scope = dict(vars(kernel))
    out = {}
    for name in FUNCTIONS:
        src = getattr(kernel, name)
        fn = types.FunctionType(src.__code__, scope, src.__name__, src.__defaults__, src.__closure__)
        fn.__module__, fn.__qualname__, fn.__doc__ = src.__module__, src.__qualname__, src.__doc__
        try:
            jitted = numba.njit(cache=True)(fn)
        except RuntimeError:  # no cache locator: nowhere to write machine code
            jitted = numba.njit(cache=False)(fn)
        scope[name] = out[name] = jitted
    return types.SimpleNamespace(**out)
