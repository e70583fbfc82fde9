"""The proxy's exceptions: one root, a subclass per kind of fault (architecture principle 5)."""

from __future__ import annotations


class ProxyError(Exception):
    """Root of every exception the `proxy` package raises on purpose."""


class ConfigError(ProxyError, ValueError):
    """A configuration value is invalid; the message names the option and the valid range."""


class WireError(ProxyError, ValueError):
    """A frame or value cannot be encoded or decoded in openpi's msgpack-numpy format.

    It subclasses `ValueError` because openpi's own codec raises `ValueError` for the dtypes
    it refuses, so code written against openpi catches ours too.
    """


class UpstreamUnavailable(ProxyError):
    """No upstream policy server answered within the configured time."""


class UpstreamFailed(ProxyError):
    """The upstream policy server reported an error (a text frame) for a request.

    `text` is what it sent, normally a Python traceback, forwarded to the client unchanged.
    """

    def __init__(self, text: str) -> None:
        super().__init__("upstream policy server reported an error")
        self.text = text
