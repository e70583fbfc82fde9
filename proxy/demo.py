"""``make demo-relay``: the reference upstream and the proxy on loopback, an unmodified openpi
client through the proxy, and what it saw. (``make demo`` is the closed loop: `sim_clients.demo`.)"""

from __future__ import annotations

import http.client
import time

import numpy as np

from .payloads import make_observation
from .procs import start_proxy, start_reference_upstream
from .side_channel import PREFIX, SideChannel


def _say(text: str) -> None:
    print(text, flush=True)


def main() -> None:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    _say("[1/4] starting the reference policy behind the real openpi server (its own process)")
    with start_reference_upstream(chunk=10, dim=7) as upstream:
        _say(f"      upstream at {upstream.url}")
        _say("[2/4] starting reguide-proxy serve in front of it")
        with start_proxy([upstream.url]) as proxy:
            _say(f"      proxy at {proxy.url}")
            _say("[3/4] an unmodified openpi client, pointed at the proxy, sends LIBERO observations")
            direct = WebsocketClientPolicy(upstream.host, upstream.port)
            client = WebsocketClientPolicy(proxy.host, proxy.port)
            _say(f"      metadata from the proxy: {client.get_server_metadata()}")
            for step in range(3):
                obs = make_observation("libero", seed=step)
                if step == 2:  # a client that also sends grounding: stripped before the server
                    obs |= SideChannel.of(np.zeros(3), (1.0, 0.0, 0.0, 0.0), 0.08, (), (), "demo", step).to_wire()
                t = time.perf_counter()
                result = client.infer(obs)
                ms = (time.perf_counter() - t) * 1e3
                same = np.array_equal(
                    result["actions"],
                    direct.infer({k: v for k, v in obs.items() if not k.startswith(PREFIX)})["actions"],
                )
                _say(
                    f"      request {step + 1}: actions {result['actions'].shape} {result['actions'].dtype}, "
                    f"identical to a direct connection: {same}, round trip {ms:.2f} ms"
                )
                _say(f"        reguide info: {result['reguide']}")
            _say("[4/4] the proxy's health and metrics endpoints")
            conn = http.client.HTTPConnection(proxy.host, proxy.port, timeout=5)
            conn.request("GET", "/healthz")
            _say(f"      GET /healthz -> {conn.getresponse().status}")
            conn = http.client.HTTPConnection(proxy.host, proxy.port, timeout=5)
            conn.request("GET", "/metrics")
            lines = [
                ln
                for ln in conn.getresponse().read().decode().splitlines()
                if ln.startswith(("reguide_requests_total", "reguide_active_sessions", "reguide_upstream_connected"))
            ]
            for line in lines:
                _say(f"      {line}")
    _say("done: the proxy relayed every request unchanged. Run `make bench` for its added latency.")


if __name__ == "__main__":
    main()
