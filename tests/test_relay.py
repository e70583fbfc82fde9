"""Integration: the real openpi client through the proxy to the real openpi server."""

from __future__ import annotations

import http.client
import json
import threading
import time

import numpy as np
import pytest
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from proxy.payloads import make_observation
from proxy.procs import start_proxy, start_reference_upstream


def _get(proc, path):
    conn = http.client.HTTPConnection(proc.host, proc.port, timeout=5)
    conn.request("GET", path)
    response = conn.getresponse()
    return response.status, response.getheader("Content-Type"), response.read()


@pytest.mark.parametrize("payload", ["libero", "droid", "aloha"])
def test_actions_and_metadata_match_a_direct_connection(upstream, proxy, payload):
    direct = WebsocketClientPolicy(upstream.host, upstream.port)
    proxied = WebsocketClientPolicy(proxy.host, proxy.port)
    assert proxied.get_server_metadata() == direct.get_server_metadata()
    for seed in range(5):
        obs = make_observation(payload, seed)
        want, got = direct.infer(obs), proxied.infer(obs)
        assert got["actions"].dtype == want["actions"].dtype
        np.testing.assert_array_equal(got["actions"], want["actions"])
        assert set(got) == set(want) | {"reguide"}
        info = got["reguide"]
        assert info["mode"] == "passthrough" and info["request"] == seed + 1
        assert all(isinstance(v, (int, float, str)) for v in info.values())


def test_the_second_of_two_sessions_sees_no_timing_of_the_first(upstream, proxy):
    """Both sessions share the proxy's one upstream connection. openpi's server reports the
    previous loop of that connection as prev_total_ms, which for the second session's first
    request would be the first session's last request and the pause after it. Through the
    proxy each session's timing is its own, as on a direct connection."""
    direct = WebsocketClientPolicy(upstream.host, upstream.port)
    direct_first = direct.infer(make_observation("libero"))["server_timing"]
    assert "prev_total_ms" not in direct_first  # what a first reply looks like
    first = WebsocketClientPolicy(proxy.host, proxy.port)
    for seed in range(3):
        first.infer(make_observation("libero", seed))
    first._ws.close()
    time.sleep(1.0)  # the upstream connection idles, as between two users
    second = WebsocketClientPolicy(proxy.host, proxy.port)
    replies = [second.infer(make_observation("libero", seed))["server_timing"] for seed in range(3)]
    assert "prev_total_ms" not in replies[0]
    assert all(0 < r["prev_total_ms"] < 900 for r in replies[1:])  # its own loops, not the idle second


def test_metadata_frame_is_relayed_byte_for_byte():
    meta = '{"reset_pose": [0.0, -0.96, 1.16, 0.0, -0.3, 0.0]}'
    with start_reference_upstream(extra=["--metadata", meta]) as up, start_proxy([up.url]) as px:
        direct = WebsocketClientPolicy(up.host, up.port)
        proxied = WebsocketClientPolicy(px.host, px.port)
        assert (
            proxied.get_server_metadata()
            == direct.get_server_metadata()
            == {"reset_pose": [0.0, -0.96, 1.16, 0.0, -0.3, 0.0]}
        )


def test_side_channel_keys_never_reach_the_server(upstream, proxy):
    # The reference policy raises if it sees a reguide/* key, so a leak would fail this request.
    proxied = WebsocketClientPolicy(proxy.host, proxy.port)
    direct = WebsocketClientPolicy(upstream.host, upstream.port)
    obs = make_observation("libero", 7)
    grounded = {**obs, "reguide/episode": "e1", "reguide/step": 3, "reguide/ee_pos": np.zeros(3)}
    got = proxied.infer(grounded)
    np.testing.assert_array_equal(got["actions"], direct.infer(obs)["actions"])
    assert got["reguide"]["side_keys"] == 3


def test_action_chunk_broker_slices_results_through_the_proxy(proxy):
    broker = ActionChunkBroker(WebsocketClientPolicy(proxy.host, proxy.port), action_horizon=5)
    obs = make_observation("libero", 1)
    steps = [broker.infer(obs) for _ in range(10)]
    assert all(step["actions"].shape == (7,) for step in steps)
    assert steps[0]["reguide"]["mode"] == "passthrough"


def test_healthz_and_metrics(proxy):
    assert _get(proxy, "/healthz") == (200, "text/plain; charset=utf-8", b"OK\n")
    WebsocketClientPolicy(proxy.host, proxy.port).infer(make_observation("libero"))
    status, ctype, body = _get(proxy, "/metrics")
    assert status == 200 and ctype.startswith("text/plain")
    text = body.decode()
    assert 'reguide_requests_total{outcome="ok"} 1.0' in text
    assert "reguide_request_seconds_bucket" in text and "reguide_active_sessions" in text
    assert "reguide_upstream_reconnects_total" in text or "reguide_upstream_connected" in text
    status, _, _ = _get(proxy, "/anything-else")
    assert status == 426


def test_eight_clients_at_once_each_get_their_own_answers(upstream):
    with start_proxy([upstream.url, upstream.url]) as px:
        direct = WebsocketClientPolicy(upstream.host, upstream.port)
        expected = {seed: direct.infer(make_observation("libero", seed))["actions"] for seed in range(8)}
        errors: list[BaseException] = []

        def run(seed: int) -> None:
            try:
                client = WebsocketClientPolicy(px.host, px.port)
                for _ in range(25):
                    np.testing.assert_array_equal(
                        client.infer(make_observation("libero", seed))["actions"], expected[seed]
                    )
            except BaseException as exc:  # reported below
                errors.append(exc)

        threads = [threading.Thread(target=run, args=(s,)) for s in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert not errors, errors
        assert 'reguide_requests_total{outcome="ok"} 200.0' in _get(px, "/metrics")[2].decode()


def test_api_key_is_required_when_set(upstream):
    with start_proxy([upstream.url], extra=["--api-key", "s3cret"]) as px:
        with pytest.raises(Exception, match="401"):
            WebsocketClientPolicy(px.host, px.port)
        with pytest.raises(Exception, match="401"):
            WebsocketClientPolicy(px.host, px.port, api_key="wrong")
        client = WebsocketClientPolicy(px.host, px.port, api_key="s3cret")
        assert client.infer(make_observation("libero"))["actions"].shape == (10, 7)
        assert _get(px, "/healthz")[0] == 200  # health stays open to orchestrators


def test_latency_bench_runs_end_to_end_with_its_calibration(tmp_path, capsys):
    from proxy.bench import BenchConfig, run

    out = tmp_path / "bench.json"
    report = run(BenchConfig(payload="libero", requests=12, warmup=2, json_out=out))
    assert json.loads(out.read_text()) == report
    assert report["request_bytes"] > 300_000
    assert report["action_mismatches"] == 0
    for key in ("direct_again", "byte_relay"):  # the byte relay passes the same frames both ways
        assert report["calibration"][key]["action_mismatches"] == 0
    for row in ("direct_ms", "proxied_ms"):
        assert 0 < report[row]["p50"] <= report[row]["p90"] <= report[row]["p99"]
    assert report["percentile_gap_ms"]["p99"] == pytest.approx(
        report["proxied_ms"]["p99"] - report["direct_ms"]["p99"], abs=1e-3
    )
    assert 0 < report["proxy_prepare_ms"]["p50"] < report["proxied_ms"]["p50"]
    printed = capsys.readouterr().out
    assert "added (paired)" in printed and "byte relay: gap of percentiles" in printed
