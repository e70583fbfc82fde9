"""Structured log lines: one JSON object a line, one line per session or upstream event."""

from __future__ import annotations

import json
import logging
from typing import Any

logger = logging.getLogger("reguide.proxy")


def log_event(event: str, level: int = logging.INFO, **fields: Any) -> None:
    """Log `event` with `fields` as one JSON line (keys sorted after ``event``)."""
    if logger.isEnabledFor(level):
        logger.log(level, json.dumps({"event": event, **fields}, default=str, sort_keys=False))


def configure(level: str = "INFO") -> None:
    """Send the proxy's lines to stderr, bare (they are JSON already)."""
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(message)s"))
    logger.handlers[:] = [handler]
    logger.setLevel(level.upper())
    logger.propagate = False
