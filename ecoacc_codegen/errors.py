"""User-facing errors.

Every error a user can cause with bad input (a config key, a CSV file, a
command-line value) is raised as an :class:`EcoAccError` whose message is one
line naming the file (and key or line) and the problem. The CLI prints it as
``ecoacc: error: <message>`` and exits with status 2; anything else is a bug
and keeps its traceback.
"""

from __future__ import annotations


class EcoAccError(Exception):
    """A problem with the user's input, reported as one line."""


class ConfigError(EcoAccError):
    """A bad configuration file or value."""


class InputDataError(EcoAccError):
    """A bad data file (drive cycle, motor map)."""
