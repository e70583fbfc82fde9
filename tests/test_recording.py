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
from proxy.procs import start_proxy, start_reference_upstream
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
