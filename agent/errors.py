"""Exceptions the agent raises for bad settings; the CLI turns them into exit status 2."""


class ConfigError(ValueError):
    """A setting is invalid. The message is one line and names the valid choices."""


def unknown_choice(what: str, value: object, choices: object) -> ConfigError:
    """Build the error for a value that is not one of `choices`."""
    listed = ", ".join(str(c) for c in choices)  # type: ignore[attr-defined]
    return ConfigError(f"unknown {what} {value!r}; choose one of: {listed}")
