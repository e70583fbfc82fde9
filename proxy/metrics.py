"""Prometheus metrics of one proxy, served as text on ``GET /metrics``."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

# Millisecond-scale buckets: the proxy adds well under a millisecond, policies take 10-1000 ms.
_BUCKETS_S = (0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0)


class ProxyMetrics:
    """The counters, gauges and histograms of one proxy, in a registry of their own."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "reguide_requests",
            "Client requests by outcome (ok, bad_request, upstream_error, upstream_unavailable, client_gone)",
            ["outcome"],
            registry=r,
        )
        self.request_seconds = Histogram(
            "reguide_request_seconds",
            "Time from a client frame received to its reply sent",
            buckets=_BUCKETS_S,
            registry=r,
        )
        self.upstream_seconds = Histogram(
            "reguide_upstream_seconds",
            "Upstream round trip of a request, retries included",
            buckets=_BUCKETS_S,
            registry=r,
        )
        self.overhead_seconds = Histogram(
            "reguide_overhead_seconds",
            "Time the proxy itself spends on a request (total minus upstream)",
            buckets=_BUCKETS_S,
            registry=r,
        )
        self.upstream_reconnects = Counter(
            "reguide_upstream_reconnects",
            "Upstream connections opened again after a loss",
            ["upstream"],
            registry=r,
        )
        self.upstream_connected = Gauge(
            "reguide_upstream_connected",
            "1 while the upstream connection is open",
            ["upstream"],
            registry=r,
        )
        self.active_sessions = Gauge("reguide_active_sessions", "Client sessions open now", registry=r)
        self.sessions = Counter("reguide_sessions", "Client sessions opened", registry=r)

        self._ok = self.requests.labels("ok")

    def observe_ok(self, t_in: float, t_up: float, t_back: float, t_out: float) -> None:
        """Count an answered request from its times [s]: arrival, sent upstream, reply, answered."""
        self._ok.inc()
        self.request_seconds.observe(t_out - t_in)
        self.upstream_seconds.observe(t_back - t_up)
        self.overhead_seconds.observe((t_out - t_in) - (t_back - t_up))

    def render(self) -> bytes:
        return generate_latest(self.registry)
