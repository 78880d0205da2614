"""The launcher's errors, in a module light enough for the command line to import up front."""

from __future__ import annotations


class LaunchError(RuntimeError):
    """A process of the team could not be started."""


class ConfigError(ValueError):
    """A team that cannot be started as configured (a bad endpoint, too many robots); one line."""
