"""The one error type for bad user input (CLI arguments, files, settings), and the exit
statuses the roles share beyond it."""

EXIT_WORLD = 3
"""The env service's exit status when its world failed: `dsarsa up` does not restart it
(a world that fails once fails again on the same requests)."""


EXIT_LOG = 4
"""A role's exit status when its work was done but its log could not be written (a full
disk, a read-only folder): `dsarsa up` names the log and does not restart it."""


class ConfigError(ValueError):
    """A setting or input file breaks a rule; the message names the value and the rule.

    The CLI prints it on one line and exits with status 2.
    """


def require(ok: bool, message: str) -> None:
    """Raise ConfigError(message) unless ok."""
    if not ok:
        raise ConfigError(message)
