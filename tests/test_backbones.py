"""Stand-in backbones: trained on the training demonstrations only, served by the real openpi
server process."""

from __future__ import annotations

import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from sim_clients.backbones import serve
from sim_clients.backbones.vinn import VinnIndex, VinnPolicy, demo_frames
from sim_clients.cli import main as sim_main
from sim_clients.record import demonstrations
from sim_clients.tasks import TRAIN


def test_vinn_returns_the_demonstrated_chunk_at_a_training_frame(tmp_path):
    demos = list(demonstrations([TRAIN["goal_bowl_plate"], TRAIN["object_soup_basket"]], 2, images=True))
    index = VinnIndex.from_frames(demo_frames(demos), horizon=16)
    index.save(tmp_path / "vinn.npz")
    policy = VinnPolicy(VinnIndex.load(tmp_path / "vinn.npz"), chunk=10, k=1)
    d, t = demos[1], 7
    obs = {"observation/image": d.obs["agentview_rgb"][t], "observation/wrist_image": d.obs["eye_in_hand_rgb"][t],
           "observation/state": d.obs["state"][t], "prompt": d.instruction}
    out = policy.infer(obs)["actions"]
    assert out.shape == (10, 7)
    np.testing.assert_allclose(out, d.actions[t:t + 10], atol=1e-5)  # its own frame is its nearest neighbour


@pytest.mark.parametrize("backbone", ["vinn", "bc"])
def test_train_and_serve_through_the_real_openpi_server(tmp_path, backbone):
    ckpt = tmp_path / f"{backbone}.npz"
    assert sim_main(["train-backbone", "--backbone", backbone, "--tasks", "object_soup_basket", "--demos", "2",
                     "--epochs", "20", "--out", str(ckpt)]) == 0
    with serve(backbone, 8, ckpt).wait_healthy(60) as server:
        client = WebsocketClientPolicy(server.host, server.port)
        rng = np.random.default_rng(0)
        obs = {
            "observation/image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
            "observation/state": np.zeros(8),
            "prompt": "pick up the alphabet soup and place it in the basket",
        }
        actions = client.infer(obs)["actions"]
    assert actions.shape == (8, 7) and np.all(np.abs(actions) <= 1.0)


def test_a_missing_checkpoint_is_a_one_line_error(tmp_path, capsys):
    assert sim_main(["serve-backbone", "--checkpoint", str(tmp_path / "none.npz")]) == 1
    assert "no VINN checkpoint" in capsys.readouterr().err


def test_bc_fits_its_training_demonstrations(tmp_path):
    from sim_clients.backbones.bc import BcModel, BcPolicy

    demos = list(demonstrations([TRAIN["object_soup_basket"]], 3, images=True))
    index = VinnIndex.from_frames(demo_frames(demos), horizon=16)
    model = BcModel.train(index.features, index.chunks, index.featurizer, hidden=(128,), epochs=200)
    model.save(tmp_path / "bc.npz")
    policy = BcPolicy(BcModel.load(tmp_path / "bc.npz"), chunk=8)
    d = demos[0]
    errors, baseline = [], []
    for t in range(0, len(d.actions) - 8, 5):
        obs = {
            "observation/image": d.obs["agentview_rgb"][t],
            "observation/wrist_image": d.obs["eye_in_hand_rgb"][t],
            "observation/state": d.obs["state"][t],
            "prompt": d.instruction,
        }
        out = policy.infer(obs)["actions"]
        assert out.shape == (8, 7) and np.all(np.abs(out) <= 1.0)
        errors.append(np.abs(out - d.actions[t : t + 8]).mean())
        baseline.append(np.abs(index.chunks[:, :8].mean(axis=0) - d.actions[t : t + 8]).mean())
    assert np.mean(errors) < 0.5 * np.mean(baseline)  # it fits its training data far better than the mean chunk
