"""The CLI's argument parser: argparse, with every error one line and exit status 2."""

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
