"""The simulated world's errors: one root, `SimError`, so that a command line can tell what a
user caused (a message and exit status 1, or 2 for a usage error) from a bug (a traceback)."""

from __future__ import annotations


class SimError(Exception):
    """Root of the errors of `sim_clients`."""


class SimInputError(SimError, ValueError):
    """A value a user gave (a flag's value, a file, a checkpoint) that cannot be used; the
    message names it."""


class UsageError(SimInputError):
    """Flags that do not go together or are out of range: the command line's usage error (exit 2)."""


class UnknownName(SimError, KeyError):
    """A cell, task or entity name that does not exist; the message lists the names that do."""

    def __str__(self) -> str:   # KeyError's own would quote the message
        return str(self.args[0]) if self.args else ""
