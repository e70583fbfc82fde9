"""Session recording and replay: what the proxy records, a replay to the same upstream that
matches, one to another that reports where, and the cap on the folder."""

from __future__ import annotations

import logging
import os
import time

import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from proxy.cli import main as proxy_main
from proxy.payloads import make_observation
from proxy.procs import free_port, start_proxy, start_reference_upstream
from proxy.recording import SUFFIX, RecordingError, Recordings, read, recordings, replay


def _record(upstream, folder, steps=4):
    with start_proxy([upstream.url], extra=["--record", str(folder)]) as px:
        client = WebsocketClientPolicy(px.host, px.port)
        for seed in range(steps):  # with a side-channel key: recorded, never sent upstream
            client.infer({**make_observation("libero", seed), "reguide/episode": "e1"})
        client._ws.close()
        deadline = time.monotonic() + 5
        while "session_end" not in px.log_text() and time.monotonic() < deadline:
            time.sleep(0.05)
    return recordings(folder)


def test_a_session_is_recorded_whole(upstream, tmp_path):
    (file,) = _record(upstream, tmp_path / "rec")
    header, steps = read(file)
    assert header["format"] == "reguide-recording" and header["upstream"] == upstream.url
    steps = list(steps)
    assert [s.step for s in steps] == [1, 2, 3, 4]
    first = steps[0]
    image = first.observation["observation/image"]
    assert isinstance(image, np.ndarray) and image.shape == (224, 224, 3) and image.dtype == np.uint8
    assert first.observation["reguide/episode"] == "e1"  # what the client sent, side channel included
    want = WebsocketClientPolicy(upstream.host, upstream.port).infer(make_observation("libero", 0))
    np.testing.assert_array_equal(first.upstream["actions"], want["actions"])
    np.testing.assert_array_equal(first.reply["actions"], want["actions"])
    assert first.reply["reguide"]["request"] == 1 and first.reguide["mode"] == "passthrough"
    assert first.raw["upstream_ms"] > 0


def test_replay_matches_the_same_upstream_and_reports_another(upstream, tmp_path, capsys):
    folder = tmp_path / "rec"
    _record(upstream, folder)
    same = replay(folder, upstream.url)
    assert same.identical and same.sessions[0]["sent"] == 4
    assert proxy_main(["replay", str(folder), "--upstream", upstream.url]) == 0
    assert "identical" in capsys.readouterr().out
    with start_reference_upstream(chunk=8) as other:
        assert proxy_main(["replay", str(folder), "--upstream", other.url, "--json", str(tmp_path / "r.json")]) == 1
    out = capsys.readouterr().out
    assert "4 steps sent, 4 differ" in out and "shape (10, 7) recorded, (8, 7) now" in out
    assert (tmp_path / "r.json").exists()


def test_the_folder_keeps_within_its_cap_dropping_the_oldest(tmp_path, caplog):
    caplog.set_level(logging.INFO)
    folder = Recordings(tmp_path, max_bytes=2**20)
    paths = []
    for k in range(3):  # three finished recordings of 600 KB, oldest first
        p = tmp_path / f"session-{k:05d}{SUFFIX}"
        p.write_bytes(b"\0" * 600_000)
        os.utime(p, (1000 + k, 1000 + k))
        paths.append(p)
    live = folder.session(9, "peer")  # an open one is never dropped
    folder.enforce()
    assert not paths[0].exists() and not paths[1].exists() and paths[2].exists() and live.path.exists()
    assert caplog.text.count("recording_dropped") == 2
    live.close()


def test_a_file_that_is_not_a_recording_is_named(tmp_path):
    bad = tmp_path / "notes.rgrec"
    bad.write_bytes(b"\x93\x01\x02\x03")
    with pytest.raises(RecordingError, match="notes.rgrec: not a reguide-recording file"):
        read(bad)
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordingError, match="no .rgrec recordings"):
        recordings(tmp_path / "empty")


def _through(px, seeds, pause_after_first=0.0):
    """Replies and round trips [s] of `seeds` observations sent through `px`."""
    client = WebsocketClientPolicy(px.host, px.port)
    replies, times = [], []
    for k, seed in enumerate(seeds):
        t = time.perf_counter()
        replies.append(client.infer(make_observation("libero", seed)))
        times.append(time.perf_counter() - t)
        if k == 0 and pause_after_first:
            time.sleep(pause_after_first)
    client._ws.close()
    return replies, times


def _wait_session_end(px):
    deadline = time.monotonic() + 5
    while "session_end" not in px.log_text() and time.monotonic() < deadline:
        time.sleep(0.05)


def test_a_slow_shadow_never_delays_or_changes_the_reply_and_is_recorded_beside_it(upstream, tmp_path):
    folder = tmp_path / "rec"
    with start_reference_upstream(extra=["--delay-ms", "400"]) as slow, \
            start_proxy([upstream.url], extra=["--record", str(folder), "--shadow", slow.url]) as px:
        time.sleep(0.5)  # let the shadow connect
        replies, times = _through(px, range(4), pause_after_first=0.8)  # step 1's shadow answers in the pause
        _wait_session_end(px)
    direct = WebsocketClientPolicy(upstream.host, upstream.port)
    for seed, reply in enumerate(replies):
        np.testing.assert_array_equal(reply["actions"], direct.infer(make_observation("libero", seed))["actions"])
    assert max(times) < 0.3  # the shadow takes 0.4 s an observation: nothing waited for it
    steps = list(read(recordings(folder)[0])[1])
    assert steps[0].shadow is not None and steps[0].raw["shadow_ms"] >= 400
    np.testing.assert_array_equal(steps[0].shadow["actions"], steps[0].upstream["actions"])  # the same policy
    assert any(s.shadow is None for s in steps[1:])  # busy with step 2 when step 3 came: not mirrored


def test_a_dead_shadow_changes_nothing(upstream, tmp_path):
    folder = tmp_path / "rec"
    dead = f"ws://127.0.0.1:{free_port()}"
    with start_proxy([upstream.url], extra=["--record", str(folder), "--shadow", dead]) as px:
        replies, times = _through(px, range(3))
        _wait_session_end(px)
    assert max(times) < 0.3 and all(r["actions"].shape == (10, 7) for r in replies)
    assert all(s.shadow is None for s in read(recordings(folder)[0])[1])


def test_shadow_needs_a_recording(capsys):
    assert proxy_main(["serve", "--upstream", "ws://x:1", "--shadow", "ws://y:2"]) == 2
    assert "--record" in capsys.readouterr().err
