"""The learned visuomotor backbone: it learns, its checkpoint round-trips and resumes, and it is
served by the real openpi server to the episode client."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from sim_clients.backbones import serve
from sim_clients.backbones.visuomotor import data
from sim_clients.backbones.visuomotor import model as M
from sim_clients.backbones.visuomotor.policy import VisuomotorPolicy
from sim_clients.backbones.visuomotor.train import NEUTRAL, TrainConfig, Trainer, augment, loss_weights
from sim_clients.cells import get_cell
from sim_clients.cli import main as sim_main
from sim_clients.episode import EpisodeConfig, run_episode
from sim_clients.tasks import TRAIN


@pytest.fixture(scope="module")
def frames():
    """Three demonstrations of one task at 48 px (the network takes any size the conv stack reduces)."""
    return data.build([TRAIN["object_soup_basket"]], 3, image_size=48, horizon=16, workers=1)


def _obs(frames, i):
    return {"observation/image": frames.images[i, 0], "observation/wrist_image": frames.images[i, 1],
            "observation/state": frames.states[i], "prompt": frames.prompts[frames.prompt[i]]}


def test_the_training_set_is_what_the_policy_will_be_served(frames):
    assert frames.images.shape[1:] == (2, 48, 48, 3) and frames.images.dtype == np.uint8
    assert frames.chunks.shape[1:] == (16, 7)
    first = frames.demo == 0
    n = int(first.sum())
    np.testing.assert_array_equal(frames.chunks[first][n - 1], np.repeat(frames.chunks[first][n - 1][:1], 16, 0))
    np.testing.assert_array_equal(frames.chunks[first][0][1], frames.chunks[first][1][0])  # next action, next frame
    assert frames.val[frames.demo == 2].all() and not frames.val[frames.demo < 2].any()  # the last demonstration


def test_loss_falls_and_the_checkpoint_round_trips(frames, tmp_path):
    trainer = Trainer(
        frames, tmp_path,
        TrainConfig(epochs=15, batch_size=32, lr=1e-3, shift=0, jitter=0.0, seed=1, threads=1, **NEUTRAL)
    )
    history = trainer.run()
    assert history[-1]["train_loss"] < 0.8 * history[0]["train_loss"]
    assert (tmp_path / "loss.png").stat().st_size > 1000
    assert json.loads((tmp_path / "history.json").read_text()) == history
    net = M.load(tmp_path)
    policy = VisuomotorPolicy(net, chunk=10)
    obs = _obs(frames, 5)
    out = policy.infer(obs)["actions"]
    assert out.shape == (10, 7) and np.all(np.abs(out) <= 1.0)
    with torch.no_grad():  # the loaded network is the trained one
        trainer.net.eval()
        ref = trainer.net.actions(
            trainer.net(
                M.images_tensor(frames.images[5:6]),
                torch.from_numpy(frames.states[5:6]),
                torch.from_numpy(M.tokens(obs["prompt"], net.config)[None]),
            )
        )
    np.testing.assert_allclose(out, np.clip(ref[0, :10].numpy(), -1, 1), atol=1e-6)


def test_an_interrupted_run_resumes_to_the_same_weights(frames, tmp_path):
    cfg = TrainConfig(epochs=4, batch_size=32, seed=3, threads=1, **NEUTRAL)
    straight = Trainer(frames, tmp_path / "a", cfg)
    straight.run()
    first = Trainer(frames, tmp_path / "b", cfg)
    first.run(stop_after=2)  # as if killed after epoch 2
    resumed = Trainer(frames, tmp_path / "b", cfg, resume=True)
    assert resumed.epoch == 2
    resumed.run()
    for (k, a), b in zip(straight.net.state_dict().items(), resumed.net.state_dict().values()):
        assert torch.equal(a, b), k


def test_resume_refuses_another_training_set(frames, tmp_path):
    Trainer(frames, tmp_path, TrainConfig(epochs=1, batch_size=32, **NEUTRAL)).run()
    other = data.FrameSet(**{**frames.__dict__, "manifest": {**frames.manifest, "per_task": 4}})
    with pytest.raises(ValueError, match="another configuration or training set"):
        Trainer(other, tmp_path, TrainConfig(epochs=1, **NEUTRAL), resume=True)


def test_a_run_started_from_a_saved_model_fine_tunes_it(frames, tmp_path):
    """--init: the run starts from the saved network (the same outputs before its first step,
    the standardisation kept) and trains on; a model that cannot read the frames is refused."""
    Trainer(frames, tmp_path / "a", TrainConfig(epochs=3, batch_size=32, lr=1e-3, seed=1, threads=1, **NEUTRAL)).run()
    start = M.load(tmp_path / "a")
    tuned = Trainer(frames, tmp_path / "b", TrainConfig(epochs=2, batch_size=32, lr=1e-4, seed=2, threads=1, **NEUTRAL),
                    init=tmp_path / "a")
    batch = (M.images_tensor(frames.images[:8]), torch.from_numpy(frames.states[:8]),
             torch.from_numpy(np.stack([M.tokens(frames.prompts[0], start.config)] * 8)))
    tuned.net.eval()
    with torch.no_grad():
        torch.testing.assert_close(tuned.net(*batch), start(*batch))
    history = tuned.run()
    fresh = Trainer(frames, tmp_path / "c",
                    TrainConfig(epochs=2, batch_size=32, lr=1e-4, seed=2, threads=1, **NEUTRAL)).run()
    assert history[0]["train_loss"] < fresh[0]["train_loss"]
    saved = M.load(tmp_path / "b").config
    assert saved.action_mean == start.config.action_mean and saved.extra["init"] == start.config.extra
    short = data.FrameSet(**{**frames.__dict__, "chunks": frames.chunks[:, :8]})
    with pytest.raises(ValueError, match="horizon 16, these frames need 8"):
        Trainer(short, tmp_path / "d", TrainConfig(epochs=1, **NEUTRAL), init=tmp_path / "a")


def test_the_referent_is_the_object_of_the_clause_in_progress():
    """`data.referent_offsets`: each clause's object, minus the TCP, until the hand opens after
    closing on it; then the next clause's; the last one stays past the end."""
    from sim_clients.record import Demo

    grip = np.array([-1, -1, 1, 1, -1, -1, 1, -1, -1], float)
    actions = np.zeros((len(grip), 7))
    actions[:, 6] = grip
    entity_pos = np.zeros((len(grip), 3, 3))
    entity_pos[:, 0], entity_pos[:, 2] = [1.0, 0, 0], [0, 2.0, 0]   # entity 1 is a destination
    ee = np.tile([0.0, 0.0, 0.5], (len(grip), 1))
    demo = Demo("t", "i", "s", "h", [{"object": "a"}, {"object": "c"}],
                [{"name": n} for n in "abc"], 0, True, actions, {"entity_pos": entity_pos, "ee_pos": ee})
    got = data.referent_offsets(demo)
    np.testing.assert_array_equal(got[:4], np.tile([1.0, 0, -0.5], (4, 1)))   # released at step 4
    np.testing.assert_array_equal(got[4:], np.tile([0, 2.0, -0.5], (5, 1)))   # and the last clause stays


def test_the_recorded_referent_is_where_the_hand_closes(frames):
    """In a real demonstration the offset is large at the start and small where the hand closes."""
    first = np.flatnonzero(frames.demo == 0)
    close = first[np.argmax(frames.chunks[first, 0, 6] > 0)]
    assert frames.referents.shape == (len(frames), 3)
    assert np.linalg.norm(frames.referents[first[0]]) > 0.1
    assert np.linalg.norm(frames.referents[close]) < 0.04


def test_the_referent_head_learns_and_is_left_out_of_the_served_model(frames, tmp_path):
    """ReferentHead: it fits the offsets of the training frames, its validation error is
    recorded; model.pt holds the network alone (it loads as one); a resume must keep the setting;
    frames without offsets are refused."""
    cfg = TrainConfig(epochs=12, batch_size=32, lr=1e-3, shift=0, jitter=0.0, seed=1, threads=1, referent_weight=1.0,
                      tail_weight=1.0, dim_weights=None)
    trainer = Trainer(frames, tmp_path, cfg)
    with torch.no_grad():
        before = trainer._errors(trainer.train_idx, train=False)[1].mean()
    history = trainer.run()
    with torch.no_grad():
        after = trainer._errors(trainer.train_idx, train=False)[1].mean()
    assert after < 0.6 * before, (before, after)
    assert all(len(h["val_referent_cm"]) == 3 for h in history)
    weights = torch.load(tmp_path / M.WEIGHTS, weights_only=True)
    assert set(weights) == set(M.VisuomotorNet(M.load(tmp_path).config).state_dict())
    with pytest.raises(ValueError, match="same --referent-weight"):
        Trainer(frames, tmp_path, replace(cfg, epochs=13, referent_weight=0.0), resume=True)
    bare = data.FrameSet(**{**frames.__dict__, "referents": None})
    with pytest.raises(ValueError, match="no referent offsets"):
        Trainer(bare, tmp_path / "b", cfg)
    with pytest.raises(ValueError, match="at least 0"):
        Trainer(frames, tmp_path / "c", replace(cfg, referent_weight=-1.0))


def test_the_probes_tell_a_policy_that_looks_from_one_that_replays():
    """`backbones.probe`: a privileged servo (it reads the simulator) follows the displaced object
    and corrects the offset approach (slopes near 1 and 0), and so does the demonstrator the
    backbones imitate; a policy that holds still does neither (0 and 1)."""
    from sim_clients import hand
    from sim_clients.backbones.probe import Reference, probe
    from sim_clients.env import TabletopEnv

    cell = get_cell("O7")
    env = TabletopEnv(cell.task.layout)
    name = cell.task.clauses[0].object

    class Servo:
        def infer(self, obs):
            centre, half = env.box(name)
            a = np.r_[np.zeros(6), -1.0]
            a[:3] = np.clip(1.3 * (np.r_[centre[:2], centre[2] + half[2] + 0.03] - env.hand.pos(env.data))
                            / hand.POS_SCALE, -1, 1)
            return {"actions": a[None]}

    class Still:
        def infer(self, obs):
            return {"actions": np.tile(np.r_[np.zeros(6), -1.0], (5, 1))}

    looks = probe(Servo(), cell, trials=1, env=env)
    assert min(looks.follow) > 0.8 and max(np.abs(looks.residual)) < 0.2, looks
    demonstrated = probe(Reference(env, cell), cell, trials=1, env=env)
    assert min(demonstrated.follow) > 0.9 and max(np.abs(demonstrated.residual)) < 0.1, demonstrated
    replays = probe(Still(), cell, trials=1, env=env)
    assert max(np.abs(replays.follow)) < 0.05 and min(replays.residual) > 0.95, replays


def test_augmentation_shifts_whole_images():
    rng = np.random.default_rng(0)
    images = torch.from_numpy(rng.random((3, 2, 3, 20, 20)).astype(np.float32))
    out = augment(images, TrainConfig(shift=2, jitter=0.0), torch.Generator().manual_seed(0))
    for n in range(3):
        for c in range(2):
            a, b = images[n, c].numpy(), out[n, c].numpy()
            assert any(
                np.array_equal(b[:, 2:-2, 2:-2], a[:, 2 + dy : 18 + dy, 2 + dx : 18 + dx])
                for dy in range(-2, 3)
                for dx in range(-2, 3)
            )


def test_the_loss_weighs_the_executed_steps_and_the_informative_columns(capsys):
    w = loss_weights(TrainConfig(executed=5, tail_weight=0.25, dim_weights=(1, 1, 1, 0.25, 0.25, 1, 1)), 16, 7)
    assert w.shape == (16, 7) and math.isclose(float(w.mean()), 1.0, rel_tol=1e-6)
    assert torch.allclose(w[:5, 0], w[0, 0]) and math.isclose(float(w[0, 0] / w[5, 0]), 4.0, rel_tol=1e-6)
    assert math.isclose(float(w[0, 0] / w[0, 3]), 4.0, rel_tol=1e-6) and float(w[0, 6]) == float(w[0, 0])
    assert torch.equal(loss_weights(TrainConfig(**NEUTRAL), 16, 7), torch.ones(16, 7))   # the neutral recipe
    for bad, message in (({"dim_weights": (1.0,) * 6}, "wanted 7 values"), ({"dim_weights": (0.0,) * 7}, "one above"),
                         ({"executed": 0}, "at least 1")):
        with pytest.raises(ValueError, match=message):
            loss_weights(TrainConfig(**bad), 16, 7)
    with pytest.raises(SystemExit) as usage:   # a malformed flag is a usage error: exit 2, argparse's usage line
        sim_main(["train-backbone", "--backbone", "visuomotor", "--dim-weights", "1,x", "--out", "unused"])
    assert usage.value.code == 2
    assert "--dim-weights: '1,x': wanted numbers" in capsys.readouterr().err


def test_the_state_rotation_is_read_continuously_through_the_axis_angle_flip():
    """A downward hand is near a half turn, where the smallest tilt flips the axis-angle's sign:
    two hand poses 0.02 rad apart must reach the network as nearly the same features."""
    net = M.VisuomotorNet(M.ModelConfig(vocabulary=("a",)))
    a, b = (Rotation.from_euler("x", sign * (math.pi - 0.01)).as_rotvec() for sign in (1, -1))
    assert np.abs(a - b).max() > 6
    fa, fb = (net.state_features(torch.tensor([[0.1, 0.0, 0.2, *r, 0.04, 0.04]], dtype=torch.float32)) for r in (a, b))
    assert fa.shape == (1, 11) and (fa - fb).abs().max() < 0.03
    np.testing.assert_allclose(M.rotation_matrix(torch.tensor(np.r_[a, b].reshape(2, 3), dtype=torch.float32)).numpy(),
                               Rotation.from_rotvec(np.r_[a, b].reshape(2, 3)).as_matrix(), atol=1e-5)


def test_prompt_tokens_map_unseen_words_to_one_token():
    cfg = M.ModelConfig(vocabulary=("bowl", "plate", "put", "the"))
    ids = M.tokens("Put the moka pot on the plate", cfg)
    assert ids.shape == (cfg.max_tokens,)
    assert list(ids[:7]) == [4, 5, M.UNKNOWN, M.UNKNOWN, M.UNKNOWN, 5, 3] and not ids[7:].any()


def test_cli_trains_and_serves_it_through_the_real_openpi_server_to_the_episode_client(tmp_path):
    ckpt = tmp_path / "visuomotor"
    assert (
        sim_main(
            [
                "train-backbone",
                "--backbone",
                "visuomotor",
                "--tasks",
                "object_soup_basket",
                "--demos",
                "2",
                "--epochs",
                "2",
                "--image-size",
                "48",
                "--workers",
                "1",
                "--out",
                str(ckpt),
            ]
        )
        == 0
    )
    assert {"model.pt", "config.json", "train_state.pt", "loss.png", "dataset.npz"} <= {p.name for p in ckpt.iterdir()}
    with serve("visuomotor", 8, ckpt).wait_healthy(60) as server:
        record = run_episode(
            EpisodeConfig(server=server.url, replan_steps=8, grounding=False, max_steps=24), get_cell("O1"), trial=0
        )
    assert record["steps"] == 24 and record["queries"] == 3


def test_bad_checkpoints_and_chunks_are_refused(tmp_path, capsys):
    assert sim_main(["serve-backbone", "--backbone", "visuomotor", "--checkpoint", str(tmp_path)]) == 1
    assert "no visuomotor checkpoint" in capsys.readouterr().err
    net = M.VisuomotorNet(M.ModelConfig(vocabulary=("a",), image_size=48))
    M.save(net, tmp_path)
    (tmp_path / M.CONFIG).write_text(json.dumps({"vocabulary": ["a"], "colour": 3}))
    with pytest.raises(ValueError, match="unknown fields in the model configuration: colour"):
        M.load(tmp_path)
    with pytest.raises(ValueError, match="longer than the model's horizon"):
        VisuomotorPolicy(net, chunk=17)
    with pytest.raises(ValueError, match="observation lacks 'observation/wrist_image'"):
        VisuomotorPolicy(net, chunk=8).infer({"observation/image": np.zeros((48, 48, 3), np.uint8)})


def test_the_default_recipe_is_the_one_the_shipped_network_was_trained_with():
    """`TrainConfig()` is the documented recipe: v10's checkpoint records the configuration it was
    trained with, and every field of it but where it ran is the default's."""
    from dataclasses import asdict
    from pathlib import Path

    recorded = json.loads((Path(__file__).resolve().parent.parent / "docs/results/visuomotor-v10/checkpoint"
                           / "config.json").read_text())["extra"]["train"]
    default = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(TrainConfig()).items()}
    assert {k: v for k, v in default.items() if k not in ("device", "threads")} == \
        {k: v for k, v in recorded.items() if k not in ("device", "threads")}
