"""Bad input and faults: each fails that client alone, or recovers without the client noticing."""

from __future__ import annotations

import asyncio
import http.client
import threading
import time

import msgpack
import numpy as np
import pytest
import websockets
from openpi_client import msgpack_numpy as openpi
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.sync.client import connect

from proxy.payloads import make_observation
from proxy.procs import free_port, start_proxy, start_reference_upstream
from proxy.ws import OPENPI_ERROR_REASON


def _raw(proc, **kwargs):
    """A plain websockets client that has read the metadata frame."""
    ws = connect(proc.url, compression=None, max_size=None, **kwargs)
    assert isinstance(ws.recv(timeout=10), bytes)
    return ws


def _expect_openpi_error(ws, text: str, code: int = 1011) -> None:
    reply = ws.recv(timeout=10)
    assert isinstance(reply, str) and text in reply, reply
    with pytest.raises(websockets.ConnectionClosed) as closed:
        ws.recv(timeout=10)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == code
    if code == 1011:
        assert closed.value.rcvd.reason == OPENPI_ERROR_REASON


def _samples(proc) -> list[tuple[str, float]]:
    """The proxy's Prometheus samples: (name with its labels, value)."""
    conn = http.client.HTTPConnection(proc.host, proc.port, timeout=5)
    conn.request("GET", "/metrics")
    lines = conn.getresponse().read().decode().splitlines()
    return [(k, float(v)) for k, v in (line.rsplit(" ", 1) for line in lines if line and not line.startswith("#"))]


def _metric(proc, name: str) -> float:
    """One sample, by its name and labels (0 if absent)."""
    return next((v for k, v in _samples(proc) if k == name), 0.0)


def _metric_sum(proc, name: str) -> float:
    """A metric summed over its labels."""
    return sum(v for k, v in _samples(proc) if k.split("{")[0] == name)


def _still_serves(proc) -> None:
    client = WebsocketClientPolicy(proc.host, proc.port)
    assert client.infer({"observation/state": np.ones(8), "prompt": "still there?"})["actions"].shape == (10, 7)


def _array_map(dtype, shape, data):
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}


BAD_FRAMES = {
    "malformed msgpack": (b"\x82\xa1a\xc1", "malformed msgpack"),
    "truncated": (b"\x82\xa1a", "truncated"),
    "not a map": (msgpack.packb([1, 2, 3]), "not a msgpack map"),
    "int map keys": (msgpack.packb({"observation/state": {1: 2}}), "int is not allowed for map key"),
    "object dtype": (msgpack.packb({"x": _array_map("|O", (1,), b"\0" * 8)}), "unsupported dtype"),
    "complex dtype": (msgpack.packb({"x": _array_map("<c16", (1,), b"\0" * 16)}), "unsupported dtype"),
    "short buffer": (msgpack.packb({"x": _array_map("<f8", (8,), b"\0" * 8)}), "needs 64 bytes"),
    "trailing bytes": (msgpack.packb({"a": 1}) + b"\x00", "trailing bytes"),
}


@pytest.mark.parametrize("name", list(BAD_FRAMES))
def test_bad_frame_fails_that_client_alone(proxy, name):
    frame, text = BAD_FRAMES[name]
    bystander = WebsocketClientPolicy(proxy.host, proxy.port)
    obs = make_observation("libero", 2)
    before = bystander.infer(obs)["actions"]
    reconnects = _metric_sum(proxy, "reguide_upstream_reconnects_total")
    ws = _raw(proxy)
    ws.send(frame)
    _expect_openpi_error(ws, text)
    np.testing.assert_array_equal(bystander.infer(obs)["actions"], before)
    assert _metric(proxy, 'reguide_requests_total{outcome="bad_request"}') == 1
    # refused before it was sent: the shared upstream connection never saw it (an openpi server
    # that fails to decode a frame closes the connection)
    assert _metric_sum(proxy, "reguide_upstream_reconnects_total") == reconnects


def test_text_frame_from_client_is_refused(proxy):
    ws = _raw(proxy)
    ws.send("hello")
    _expect_openpi_error(ws, "expected a binary frame")
    _still_serves(proxy)


def test_openpi_client_sees_the_error_as_openpi_reports_it(proxy):
    client = WebsocketClientPolicy(proxy.host, proxy.port)
    with pytest.raises(ValueError, match="Unsupported dtype"):
        client.infer({"x": np.zeros(2, dtype=np.complex64)})  # openpi's own packer refuses it first
    client._ws.send(msgpack.packb({"x": _array_map("|O", (1,), b"\0" * 8)}))
    reply = client._ws.recv(timeout=10)  # what WebsocketClientPolicy.infer turns into its RuntimeError
    assert isinstance(reply, str) and reply.startswith("reguide proxy: bad observation frame: unsupported dtype")


def test_oversize_frame_gets_an_explanation_and_1009(upstream):
    with start_proxy([upstream.url], extra=["--max-message-bytes", "200000"]) as px:
        ws = _raw(px)
        ws.send(openpi.packb(make_observation("libero")))  # 301 kB
        _expect_openpi_error(ws, "exceeds the limit of 200000 bytes", code=1009)
        ws = _raw(px)  # beyond twice the limit, cut off from the frame header alone
        try:
            ws.send(b"\0" * 1_000_000)
        except websockets.ConnectionClosed:
            pass
        with pytest.raises(websockets.ConnectionClosed) as closed:
            ws.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
        _still_serves(px)


def test_fragmented_message_is_assembled(upstream, proxy):
    obs = make_observation("libero", 4)
    frame = openpi.packb(obs)
    ws = _raw(proxy)
    ws.send([frame[i:i + 50_000] for i in range(0, len(frame), 50_000)])
    got = openpi.unpackb(ws.recv(timeout=10))
    want = WebsocketClientPolicy(upstream.host, upstream.port).infer(obs)
    np.testing.assert_array_equal(got["actions"], want["actions"])


def test_client_that_leaves_mid_request_disturbs_nobody():
    with start_reference_upstream(extra=["--delay-ms", "300"]) as up, start_proxy([up.url]) as px:
        ws = _raw(px)
        ws.send(openpi.packb(make_observation("libero")))
        ws.close()  # before the reply
        t = time.monotonic()
        _still_serves(px)  # waits for the abandoned reply on the shared upstream connection, then its own
        assert time.monotonic() - t < 5
        deadline = time.monotonic() + 5
        while _metric(px, 'reguide_requests_total{outcome="client_gone"}') != 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _metric(px, 'reguide_requests_total{outcome="client_gone"}') == 1


def test_upstream_exception_goes_to_that_client_as_openpi_sends_it():
    with start_reference_upstream(extra=["--raise-on", "fail_me"]) as up, \
            start_proxy([up.url], extra=["--relay-tracebacks"]) as px:
        bystander = WebsocketClientPolicy(px.host, px.port)
        client = WebsocketClientPolicy(px.host, px.port)
        with pytest.raises(RuntimeError, match="(?s)Error in inference server:\nTraceback.*asked to fail"):
            client.infer({**make_observation("libero"), "fail_me": 1})
        with pytest.raises(websockets.ConnectionClosed) as closed:
            client._ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1011 and closed.value.rcvd.reason == OPENPI_ERROR_REASON
        _still_serves(px)
        assert bystander.infer(make_observation("libero"))["actions"].shape == (10, 7)


def test_by_default_an_upstream_traceback_stays_in_the_proxys_log():
    with start_reference_upstream(extra=["--raise-on", "fail_me"]) as up, start_proxy([up.url]) as px:
        ws = _raw(px)
        ws.send(openpi.packb({**make_observation("libero"), "fail_me": 1}))
        reply = ws.recv(timeout=10)
        assert isinstance(reply, str) and "failed on this request" in reply and "--relay-tracebacks" in reply
        assert "Traceback" not in reply and "asked to fail" not in reply
        with pytest.raises(websockets.ConnectionClosed) as closed:
            ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1011 and closed.value.rcvd.reason == OPENPI_ERROR_REASON
        deadline = time.monotonic() + 5
        while "asked to fail" not in px.log_text() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "upstream_traceback" in px.log_text() and "asked to fail" in px.log_text()
        _still_serves(px)


def test_a_session_beyond_max_sessions_is_refused_with_the_reason(upstream):
    with start_proxy([upstream.url], extra=["--max-sessions", "1"]) as px:
        first = _raw(px)
        with pytest.raises(websockets.InvalidStatus) as refused:
            _raw(px)
        assert refused.value.response.status_code == 503
        assert b"--max-sessions 1" in refused.value.response.body
        first.close()
        deadline = time.monotonic() + 5
        while True:  # the slot frees once the proxy has seen the first session end
            try:
                second = _raw(px)
                break
            except websockets.InvalidStatus:
                assert time.monotonic() < deadline
                time.sleep(0.05)
        second.send(openpi.packb(make_observation("libero")))
        assert openpi.unpackb(second.recv(timeout=10))["actions"].shape == (10, 7)
        second.close()


def test_upstream_killed_and_restarted_loses_no_request():
    port = free_port()
    slow = ["--delay-ms", "400", "--delay-key", "slow"]  # only request 50 is slow, so it is in flight at the kill
    ups = [start_reference_upstream(port, extra=slow)]

    def crash_and_restart():
        ups[0].kill()
        ups.append(start_reference_upstream(port, extra=slow, wait=False))  # up again while requests wait

    with start_proxy([ups[0].url]) as px:
        obs = make_observation("libero", 0)
        expected = WebsocketClientPolicy(ups[0].host, port).infer(obs)["actions"]
        client = WebsocketClientPolicy(px.host, px.port)
        answers = []
        for i in range(200):
            if i == 50:
                threading.Timer(0.1, crash_and_restart).start()
            answers.append(client.infer({**obs, "slow": 1} if i == 50 else obs)["actions"])
        for proc in ups:
            proc.stop()
        assert len(ups) == 2 and len(answers) == 200
        for actions in answers:
            np.testing.assert_array_equal(actions, expected)
        log = px.log_text()
        assert _metric(px, f'reguide_upstream_reconnects_total{{upstream="0:{ups[0].url}"}}') >= 1
        assert "upstream_lost" in log and "request_resent" in log


def test_unreachable_upstream_fails_after_the_timeout():
    dead = f"ws://127.0.0.1:{free_port()}"
    with start_proxy([dead], extra=["--upstream-timeout", "1"]) as px:
        t = time.monotonic()
        ws = connect(px.url, compression=None, max_size=None)
        _expect_openpi_error(ws, "no upstream answered within --upstream-timeout 1 s")
        assert 0.9 < time.monotonic() - t < 5


def test_pings_are_answered_during_a_long_inference():
    with start_reference_upstream(extra=["--delay-ms", "1500"]) as up, start_proxy([up.url]) as px:
        ws = _raw(px, ping_interval=0.2, ping_timeout=0.5)
        ws.send(openpi.packb(make_observation("libero")))
        assert openpi.unpackb(ws.recv(timeout=10))["actions"].shape == (10, 7)


def test_upstream_api_key_is_sent():
    seen: list[str | None] = []
    ready = threading.Event()
    port = free_port()

    async def handler(ws):
        seen.append(ws.request.headers.get("Authorization"))
        await ws.send(b"\x80")
        async for _message in ws:
            await ws.send(openpi.packb({"actions": np.zeros((2, 2))}))

    async def serve():
        async with websockets.serve(handler, "127.0.0.1", port, compression=None, max_size=None):
            ready.set()
            await asyncio.sleep(30)

    threading.Thread(target=lambda: asyncio.run(serve()), daemon=True).start()
    assert ready.wait(10)
    with start_proxy([f"ws://127.0.0.1:{port}"], extra=["--upstream-api-key", "k3y"]) as px:
        client = WebsocketClientPolicy(px.host, px.port)
        assert client.infer({"a": 1})["actions"].shape == (2, 2)
    assert seen and set(seen) == {"Api-Key k3y"}


@pytest.mark.parametrize("argv, message", [
    ([], "at least one --upstream"),
    (["--upstream", "http://x:1"], "not a ws:// or wss:// URL"),
    (["--upstream", "ws://x:1", "--upstream-timeout", "-1"], "negative"),
    (["--upstream", "ws://x:1", "--max-message-bytes", "10"], "below 1024"),
    (["--upstream", "ws://x:1", "--max-sessions", "0"], "at least 1"),
    (["--upstream", "ws://x:1", "--tls-cert", "cert.pem"], "go together"),
    (["--upstream", "ws://x:1", "--tls-cert", "none.pem", "--tls-key", "none.pem"], "no such file"),
])
def test_bad_configuration_is_a_one_line_error(argv, message, capsys):
    from proxy.cli import main

    assert main(["serve", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_slow_upstream_times_out_and_its_late_reply_is_never_used():
    with start_reference_upstream(extra=["--delay-ms", "1500", "--delay-key", "slow"]) as up, \
            start_proxy([up.url], extra=["--upstream-timeout", "0.5"]) as px:
        ws = _raw(px)
        ws.send(openpi.packb({**make_observation("libero"), "slow": 1}))
        _expect_openpi_error(ws, "no upstream answered within --upstream-timeout 0.5 s")
        obs = {"observation/state": np.full(8, 0.5), "prompt": "after the timeout"}
        want = WebsocketClientPolicy(up.host, up.port).infer(obs)["actions"]
        np.testing.assert_array_equal(WebsocketClientPolicy(px.host, px.port).infer(obs)["actions"], want)


def test_frames_sent_without_waiting_are_answered_in_order(upstream, proxy):
    observations = [make_observation("droid", seed) for seed in range(4)]
    direct = WebsocketClientPolicy(upstream.host, upstream.port)
    ws = _raw(proxy)
    for obs in observations:
        ws.send(openpi.packb(obs))
    for obs in observations:
        np.testing.assert_array_equal(openpi.unpackb(ws.recv(timeout=10))["actions"], direct.infer(obs)["actions"])


def _self_signed(tmp_path):
    """A certificate for 127.0.0.1 and its key, made here (PEM files)."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "reguide test")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=1))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), False)
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), True)
            .sign(key, hashes.SHA256()))
    cert_path, key_path = tmp_path / "cert.pem", tmp_path / "key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    return str(cert_path), str(key_path)


def test_wss_end_to_end_with_a_self_signed_certificate(upstream, tmp_path):
    """A client speaks wss to a TLS proxy, which trusts nothing new; a proxy reaches a wss://
    upstream checked against the certificate it is given; an untrusting client is refused."""
    import ssl

    cert, key = _self_signed(tmp_path)
    obs = make_observation("libero")
    with start_proxy([upstream.url], tls=(cert, key)) as secure:
        assert secure.url.startswith("wss://")
        ws = connect(secure.url, compression=None, max_size=None, ssl=ssl.create_default_context(cafile=cert))
        assert isinstance(ws.recv(timeout=10), bytes)
        ws.send(openpi.packb(obs))
        got = openpi.unpackb(ws.recv(timeout=10))
        want = WebsocketClientPolicy(upstream.host, upstream.port).infer(obs)["actions"]
        np.testing.assert_array_equal(got["actions"], want)
        ws.close()
        with pytest.raises(ssl.SSLCertVerificationError):
            connect(secure.url, compression=None, max_size=None, open_timeout=5)  # the system's CAs do not know it

    ready, port = threading.Event(), free_port()
    served = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    served.load_cert_chain(cert, key)

    async def handler(ws):  # a policy server behind TLS
        await ws.send(b"\x80")
        async for _message in ws:
            await ws.send(openpi.packb({"actions": np.ones((3, 7))}))

    async def serve():
        async with websockets.serve(handler, "127.0.0.1", port, compression=None, max_size=None, ssl=served):
            ready.set()
            await asyncio.sleep(30)

    threading.Thread(target=lambda: asyncio.run(serve()), daemon=True).start()
    assert ready.wait(10)
    with start_proxy([f"wss://127.0.0.1:{port}"], extra=["--upstream-ca", cert]) as front:
        through = WebsocketClientPolicy(front.host, front.port).infer(obs)["actions"]
        np.testing.assert_array_equal(through, np.ones((3, 7)))
