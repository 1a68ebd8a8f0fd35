"""The argument parser of every `dsarsa` command: each error is one line naming the value
(a ConfigError, which the CLI prints and exits 2 on), and a negative number in any float
form is a value, not an option.

It imports nothing but the standard library and dsarsa's errors, so `dsarsa --version` and
`dsarsa --help` load no role and no zenoh.
"""

from __future__ import annotations

import argparse
import re

from dsarsa.common.errors import ConfigError


class ArgumentParser(argparse.ArgumentParser):
    """argparse, but every error is one line naming the value, with exit status 2, and a
    negative number in any float form (-1e3, -inf) is a value, not an option."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # argparse's own pattern takes only -12 and -1.5 (a private attribute, 3.11-3.13).
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^-inf$")

    def error(self, message: str):  # noqa: D401 - argparse's hook
        raise ConfigError(message)
