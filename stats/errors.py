"""The stats package's exceptions: one root, and one for bad input that says where it is."""

from __future__ import annotations


class StatsError(Exception):
    """Root of every exception `stats` raises on purpose."""


class StatsInputError(StatsError, ValueError):
    """A demonstrations file (or a statistics file) is malformed; the message names the file,
    the demonstration and the field."""

    def __init__(self, path: str, what: str, demo: str | None = None, field: str | None = None) -> None:
        where = str(path) + (f", demo {demo}" if demo is not None else "") + (f", field {field}" if field else "")
        super().__init__(f"{where}: {what}")
        self.path, self.demo, self.field = str(path), demo, field


class StatsValueError(StatsError, ValueError):
    """A value given to mining or loading (a quantile level, a scene encoder, a field's content)
    that cannot be used; the message names it."""
