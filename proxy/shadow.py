"""``--shadow URL``: mirror each observation to a second policy server, for comparison.

Every observation that goes to the primary upstream is also sent, as the very bytes the
primary got, to the shadow, if the shadow's connection is free at that moment; its answer is
written into the session's recording (``--record``) beside the primary's (`recording`). The
shadow never delays or changes a reply: nothing the client gets waits for it, an observation
that finds the shadow busy is not mirrored, and a shadow that is down is reconnected in the
background with the usual backoff, its pending request given up after `TIMEOUT`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

from .config import ProxyConfig
from .metrics import ProxyMetrics
from .upstream import Pin, Result, UpstreamPool

TIMEOUT = 10.0
"""The longest a mirrored request waits for the shadow, reconnects included [s]."""


class Shadow:
    def __init__(self, config: ProxyConfig, metrics: ProxyMetrics) -> None:
        assert config.shadow is not None
        self.pool = UpstreamPool(replace(config, upstreams=(config.shadow,), upstream_timeout=TIMEOUT), metrics)
        self.slot = self.pool.slots[0]

    def warm(self) -> None:
        self.pool.warm()

    def mirror(self, frame: bytes | memoryview, on_done: Callable[[Result, float], None]) -> bool:
        """Send `frame` if the shadow is free (then `on_done(result, ms)` follows); else False."""
        if not self.slot.idle:
            if not self.slot.connected:
                self.slot.reconnect()
            return False
        start = time.perf_counter()
        self.pool.submit(Pin(self.slot, self.slot.metadata), frame,
                         lambda result: on_done(result, (time.perf_counter() - start) * 1e3))
        return True

    async def close(self) -> None:
        await self.pool.close()
