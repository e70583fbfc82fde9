"""Fixtures that start real peer processes on loopback: the reference upstream (the real
`openpi_server`) and the proxy (`reguide-proxy serve`), each in a process of its own."""

from __future__ import annotations

import pytest

from proxy.procs import start_proxy, start_reference_upstream


@pytest.fixture
def upstream():
    with start_reference_upstream() as proc:
        yield proc


@pytest.fixture
def proxy(upstream):
    with start_proxy([upstream.url]) as proc:
        yield proc
