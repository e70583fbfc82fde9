"""The proxy's configuration: one frozen dataclass, checked on construction (principle 10)."""

from __future__ import annotations

import ssl
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from .errors import ConfigError

DEFAULT_MAX_MESSAGE_BYTES = 64 * 2**20


@dataclass(frozen=True)
class ProxyConfig:
    """What `reguide-proxy serve` runs with.

    upstreams: policy server URLs (``ws://HOST:PORT``); a URL given twice opens two
        connections to it, each carrying one request at a time (openpi servers serialise).
    host, port: where clients connect (port 0 picks a free one).
    max_message_bytes: the largest client frame accepted [bytes]; over it, error frame and 1009.
    upstream_timeout: the longest a request (or a new session's metadata) waits for an upstream,
        reconnects included [s]; 0 waits forever.
    api_key: when set, clients must send ``Authorization: Api-Key <key>`` (else HTTP 401).
    upstream_api_key: sent to the upstreams the same way.
    reconnect_backoff: first and largest wait between upstream connection attempts [s].
    stats: the statistics file (``reguide-stats mine``); without it the proxy only relays.
    tolerance_floor: [m] every horizontal tolerance of the statistics below it is raised to it
        (the grounding's measured horizontal error, `stats.schema.Stats.floored`).
    profile: the action layout of the backbone (P1, `guidance.profiles`): ``delta-eef``,
        ``abs-eef`` or ``joint``.
    robot_model, robot_site, robot_joints: for ``joint``, the arm's MJCF, its tool site and its
        joints in action order (default: every hinge and slide joint).
    replan_steps: actions the client executes per chunk (h).
    trace_dir: where each session writes its JSON-lines trace of decisions.
    ablation: comma list of ablations (A1..A6 or their names, `guidance.ablations`).
    acceptance: the acceptance region Omega_d, ``range_and_scatter`` (paper) or ``scatter`` (V1).
    replace: the hand-back replacement study, ``none``, ``default`` or ``hold`` (`guidance.replacement`).
    max_sessions: the most client sessions open at once (None: no limit); beyond it a client
        gets HTTP 503 with the reason.
    relay_tracebacks: pass an upstream's traceback on to the client (openpi's server sends it);
        by default the client gets a one-line reason and the traceback goes to the proxy's log.
    tls_cert, tls_key: a PEM certificate (chain) and its key: clients then connect with wss://
        (and ``/healthz`` is https).
    upstream_ca: a PEM file of CA certificates that ``wss://`` upstreams are checked against
        (default: the system's).
    record_dir: record every session there (`recording`); record_max_bytes caps the folder
        (the oldest recordings are dropped, and logged).
    shadow: a second policy server each observation is mirrored to, its answers recorded
        beside the primary's (`shadow`; needs record_dir).
    client: a client profile (a preset name or a file, `derive.profile`): for a client that
        sends no ``reguide/*`` key, the proxy derives the side channel from its images, state
        and prompt (needs stats).
    detector: the fitted segmenter the derivation registers the scene with (``fitted:DIR``);
        by default the client profile's own.
    aliases: an alias file of phrases for the instruction parser (`derive.vocabulary`).
    grounding_workers: worker processes that register scenes for the derivation.
    """

    upstreams: tuple[str, ...]
    host: str = "127.0.0.1"
    port: int = 8001
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    upstream_timeout: float = 30.0
    api_key: str | None = None
    upstream_api_key: str | None = None
    reconnect_backoff: tuple[float, float] = field(default=(0.05, 2.0))
    stats: str | None = None
    tolerance_floor: float | None = None
    profile: str = "delta-eef"
    robot_model: str | None = None
    robot_site: str = "tcp"
    robot_joints: tuple[str, ...] | None = None
    replan_steps: int = 5
    trace_dir: str | None = None
    ablation: str | None = None
    acceptance: str = "range_and_scatter"
    replace: str = "none"
    max_sessions: int | None = None
    relay_tracebacks: bool = False
    tls_cert: str | None = None
    tls_key: str | None = None
    upstream_ca: str | None = None
    record_dir: str | None = None
    record_max_bytes: int = 2**30
    shadow: str | None = None
    client: str | None = None
    detector: str | None = None
    aliases: str | None = None
    grounding_workers: int = 1

    def __post_init__(self) -> None:
        if not self.upstreams:
            raise ConfigError("at least one --upstream ws://HOST:PORT is required")
        for url in self.upstreams:
            parts = urlsplit(url)
            if parts.scheme not in ("ws", "wss") or not parts.hostname:
                raise ConfigError(f"--upstream {url!r} is not a ws:// or wss:// URL with a host")
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"--port {self.port} is outside 0..65535")
        if self.max_message_bytes < 1024:
            raise ConfigError(f"--max-message-bytes {self.max_message_bytes} is below 1024")
        if self.upstream_timeout < 0:
            raise ConfigError(f"--upstream-timeout {self.upstream_timeout} is negative (0 waits forever)")
        from .guidance.profiles import NAMES

        if self.profile not in NAMES:
            raise ConfigError(f"--profile {self.profile!r} is unknown; profiles: {', '.join(NAMES)}")
        if (self.profile == "joint") != (self.robot_model is not None):
            raise ConfigError("--robot-model goes with --profile joint, and --profile joint needs it")
        if self.tolerance_floor is not None and not (self.tolerance_floor >= 0 and self.stats is not None):
            raise ConfigError(f"--tolerance-floor {self.tolerance_floor} must be a non-negative length [m], "
                              "with --stats")
        if self.replan_steps < 1:
            raise ConfigError(f"--replan-steps {self.replan_steps} must be at least 1")
        from .guidance.ablations import Ablations

        try:
            Ablations.parse(self.ablation)
        except ValueError as exc:
            raise ConfigError(f"--ablation: {exc}") from None
        if self.acceptance not in ("range_and_scatter", "scatter"):
            raise ConfigError(f"--acceptance {self.acceptance!r}: choose range_and_scatter or scatter")
        from .guidance.replacement import MODES

        if self.replace not in MODES:
            raise ConfigError(f"--replace {self.replace!r}: choose one of {', '.join(MODES)}")
        if self.max_sessions is not None and self.max_sessions < 1:
            raise ConfigError(f"--max-sessions {self.max_sessions} must be at least 1")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ConfigError("--tls-cert and --tls-key go together")
        files = (("--tls-cert", self.tls_cert), ("--tls-key", self.tls_key), ("--upstream-ca", self.upstream_ca))
        for flag, path in files:
            if path is not None and not Path(path).is_file():
                raise ConfigError(f"{flag} {path}: no such file")
        if self.tls_cert is not None:
            try:
                self.server_ssl()
            except (ssl.SSLError, OSError) as exc:
                raise ConfigError(f"--tls-cert/--tls-key: cannot load them: {exc}") from None
        if self.shadow is not None:
            parts = urlsplit(self.shadow)
            if parts.scheme not in ("ws", "wss") or not parts.hostname:
                raise ConfigError(f"--shadow {self.shadow!r} is not a ws:// or wss:// URL with a host")
            if self.record_dir is None:
                raise ConfigError("--shadow records the shadow's answers: give --record DIR too")
        if self.record_max_bytes < 2**20:
            raise ConfigError(f"--record-max-bytes {self.record_max_bytes} is below 1M")
        if self.client is not None and self.stats is None:
            raise ConfigError("--client derives the side channel for guidance: give --stats too")
        if (self.detector is not None or self.aliases is not None) and self.client is None:
            raise ConfigError("--detector and --aliases go with --client")
        if self.detector is not None and not self.detector.startswith("fitted:"):
            raise ConfigError(f"--detector {self.detector!r}: the derivation's detector is fitted:DIR (a folder "
                              "written by reguide-sim fit-detector)")
        if self.grounding_workers < 1:
            raise ConfigError(f"--grounding-workers {self.grounding_workers} must be at least 1")
        first, largest = self.reconnect_backoff
        if not 0 < first <= largest:
            raise ConfigError(f"reconnect backoff {self.reconnect_backoff} must satisfy 0 < first <= largest")

    def server_ssl(self) -> ssl.SSLContext | None:
        """The TLS context clients connect with (None: plain ws)."""
        if self.tls_cert is None:
            return None
        ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        ctx.load_cert_chain(self.tls_cert, self.tls_key)
        return ctx

    def upstream_ssl(self, url: str) -> ssl.SSLContext | None:
        """The TLS context a ``wss://`` upstream is checked with (None for ws://)."""
        if not url.startswith("wss://"):
            return None
        return ssl.create_default_context(cafile=self.upstream_ca)

    @property
    def deadline_s(self) -> float | None:
        """`upstream_timeout` as asyncio wants it: None for no limit."""
        return self.upstream_timeout or None
