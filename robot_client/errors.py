"""The robot client's errors: one root, `RobotError`, so that ``reguide-robot`` can tell what a
user or the robot caused (a message and exit status 1, or 2 for a usage error) from a bug (a
traceback)."""

from __future__ import annotations


class RobotError(Exception):
    """Root of the errors of `robot_client`."""


class RobotInputError(RobotError, ValueError):
    """A value a user gave (a flag's value, a calibration or cells file) that cannot be used."""


class UsageError(RobotInputError):
    """Flags that do not go together or are out of range: the command line's usage error (exit 2)."""
