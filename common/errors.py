"""The one error type for bad user input (CLI arguments, files, settings)."""


class ConfigError(ValueError):
    """A setting or input file breaks a rule; the message names the value and the rule.

    The CLI prints it on one line and exits with status 2.
    """


def require(ok: bool, message: str) -> None:
    """Raise ConfigError(message) unless ok."""
    if not ok:
        raise ConfigError(message)
