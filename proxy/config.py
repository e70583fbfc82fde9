"""The proxy's configuration: one frozen dataclass whose fields declare the command line's
options, checked on construction (principle 10)."""

from __future__ import annotations

import ssl
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from .errors import ConfigError
from .options import declared, flag_of, option
from .recording import file_size_cap

DEFAULT_MAX_MESSAGE_BYTES = 64 * 2**20


def _names(text: str) -> tuple[str, ...]:
    """``J1,J2,..`` as a tuple of names."""
    return tuple(name for name in text.split(",") if name)


@dataclass(frozen=True, kw_only=True)
class ProxyConfig:
    """What `reguide-proxy serve` runs with: each field declared once, with its flag, help and
    unit (`options`); ``docs/proxy-options.md`` is generated from these declarations.

    reconnect_backoff: first and largest wait between upstream connection attempts [s] (no flag).
    """

    upstreams: tuple[str, ...] = option(
        flag="--upstream", metavar="URL", repeat=True, shown_default="(required)",
        help="policy server ws://HOST:PORT or wss://; a URL given twice opens two connections to it, each "
             "carrying one request at a time (openpi servers serialise)")
    host: str = option("127.0.0.1", help="the address clients connect to")
    port: int = option(8001, help="the port clients connect to (0 picks a free one)")
    max_message_bytes: int = option(
        DEFAULT_MAX_MESSAGE_BYTES, metavar="N", unit="bytes", shown_default="64 MiB",
        help="largest client message; over it the client gets an explaining text frame and close 1009")
    upstream_timeout: float = option(
        30.0, metavar="S", unit="s",
        help="longest wait for an upstream's answer (or a new session's metadata), reconnects included; "
             "0 waits forever")
    api_key: str | None = option(None, metavar="KEY",
                                 help="clients must send openpi's 'Authorization: Api-Key KEY' (else HTTP 401)")
    upstream_api_key: str | None = option(None, metavar="KEY", help="sent to the upstreams the same way")
    stats: str | None = option(None, metavar="FILE",
                               help="statistics file from reguide-stats mine: turns guidance on; without it the "
                                    "proxy only relays")
    tolerance_floor: float | None = option(
        None, metavar="M", unit="m", parse=float,
        help="every horizontal tolerance of the statistics below M is raised to M: the grounding's measured "
             "horizontal error (p90), e.g. 0.026 for a detector with depth on a robot (needs --stats)")
    profile: str = option(
        "delta-eef", metavar="NAME", choices=("delta-eef", "abs-eef", "joint"),
        help="action layout of the backbone (P1): delta-eef (7-D deltas, LIBERO scales), abs-eef (absolute TCP "
             "pose [x y z rx ry rz gripper], rotation vector, world frame) or joint (absolute joint targets plus "
             "gripper); docs/proxy.md, Action profiles")
    robot_model: str | None = option(
        None, metavar="MJCF", help="for --profile joint: the arm's MJCF, whose forward and inverse kinematics the "
                                   "profile uses")
    robot_site: str = option("tcp", metavar="NAME", help="the tool site of --robot-model")
    robot_joints: tuple[str, ...] | None = option(
        None, metavar="J1,J2,..", parse=_names, shown_default="every hinge and slide joint",
        help="the joints of --robot-model in action order")
    replan_steps: int = option(5, metavar="H", help="actions the client executes per chunk")
    trace_dir: str | None = option(None, metavar="DIR", help="write one JSON-lines trace of decisions per session "
                                                             "here")
    ablation: str | None = option(None, metavar="IDS",
                                  help="comma list of the paper's ablations, e.g. A3 or A1,A6 "
                                       "(proxy/guidance/ablations.py)")
    beyond: str | None = option(None, metavar="IDS", shown_default="X1 (the grasp-height gate, where the statistics "
                                                                  "hold its bands)",
                                help="comma list of the mechanisms beyond the paper to run, e.g. X1,X2, or none for "
                                     "the paper-exact method (proxy/guidance/beyond.py; docs/mechanisms.md)")
    acceptance: str = option("range_and_scatter", metavar="NAME", choices=("range_and_scatter", "scatter"),
                             help="acceptance region Omega_d of a placement: the paper's, or the V1 variant")
    replace: str = option("none", metavar="MODE", choices=("none", "default", "hold"),
                          help="the hand-back replacement study: scripted actions instead of the policy's after the "
                               "first hand-back (proxy/guidance/replacement.py)")
    max_sessions: int | None = option(None, metavar="N", parse=int,
                                      help="most client sessions open at once; beyond it a client gets HTTP 503 "
                                           "with the reason")
    relay_tracebacks: bool = option(
        False, switch=True,
        help="pass an upstream's traceback on to the client, as openpi's server sends it; by default the client "
             "gets a one-line reason and the traceback goes to the proxy's log")
    tls_cert: str | None = option(None, metavar="PEM",
                                  help="serve wss:// (and an https /healthz) with this certificate (chain)")
    tls_key: str | None = option(None, metavar="PEM", help="the private key of --tls-cert")
    upstream_ca: str | None = option(None, metavar="PEM", shown_default="the system's",
                                     help="CA certificates that wss:// upstreams are checked against")
    record_dir: str | None = option(
        None, flag="--record", metavar="DIR",
        help="record every session (observations, upstream results, replies, timings, decisions) in DIR; "
             "docs/proxy.md, Recording and replay")
    record_max_bytes: int = option(
        2**30, metavar="SIZE", parse=file_size_cap, shown_default="`1G`",
        help="cap on the --record folder, e.g. 500M or 2G; the oldest recordings are dropped, and each drop is "
             "logged")
    shadow: str | None = option(
        None, metavar="URL",
        help="mirror each observation to this second policy server when it is free and record its chunk beside "
             "the primary's (needs --record); it never delays or changes a reply")
    client: str | None = option(
        None, metavar="FILE|PRESET",
        help="a client profile (libero-openpi, reguide-sim, or a file): derive the side channel of a client that "
             "sends only openpi's keys (needs --stats; docs/client-profiles.md)")
    detector: str | None = option(
        None, metavar="fitted:DIR", shown_default="the profile's own",
        help="the segmenter fitted on the demonstrations that --client registers scenes with "
             "(reguide-sim fit-detector)")
    aliases: str | None = option(
        None, metavar="FILE",
        help='phrases the instruction parser does not know, {"objects": {"cup": "mug"}, "destinations": {...}}')
    grounding_workers: int = option(1, metavar="N", help="worker processes that register scenes for --client")
    log_level: str = option("INFO", metavar="LEVEL", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                            help="the least severe log line written to stderr (one JSON object a line)")
    reconnect_backoff: tuple[float, float] = (0.05, 2.0)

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
        for f, opt in declared(ProxyConfig):
            if opt.choices and getattr(self, f.name) not in opt.choices:
                raise ConfigError(f"{flag_of(f, opt)} {getattr(self, f.name)!r} is unknown; choose one of "
                                  f"{', '.join(opt.choices)}")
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
        from .guidance.beyond import Beyond

        try:
            Beyond.parse(self.beyond)
        except ValueError as exc:
            raise ConfigError(f"--beyond: {exc}") from None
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


def options_page() -> str:
    """``docs/proxy-options.md``, generated from the declarations above:
    ``python -m proxy.config > docs/proxy-options.md`` (a test fails when the page drifts)."""
    from .options import markdown

    return ("# The proxy's options\n\n"
            "`reguide-proxy serve` takes these options. This page is generated from their declarations in "
            "`proxy/config.py` (`python -m proxy.config > docs/proxy-options.md`); `reguide-proxy serve --help` "
            "prints the same. What the proxy does with them is in [proxy.md](proxy.md); the options of a client "
            "profile are in [client-profiles.md](client-profiles.md).\n\n" + markdown(ProxyConfig))


if __name__ == "__main__":
    print(options_page(), end="")
