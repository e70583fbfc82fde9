"""The simulated world: cells, demonstrator, recordings and the episode client."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from proxy.procs import start_proxy, start_reference_upstream
from sim_clients import cells as cells_mod
from sim_clients import hand
from sim_clients.axes import AXES
from sim_clients.catalog import FIXTURES, OBJECTS
from sim_clients.cells import CELLS, get_cell, initial_state, validate
from sim_clients.cli import main as sim_main
from sim_clients.demonstrator import Demonstrator, turn
from sim_clients.env import InitialState, Pose, TabletopEnv
from sim_clients.episode import EpisodeConfig, run_episode
from sim_clients.record import demonstrate, read, write
from sim_clients.scene import HOSTS, Entity, Layout
from sim_clients.tasks import TRAIN


def test_catalogue_has_the_breadth_the_benchmark_needs():
    geometries = {tuple(p.size for p in t.parts) for t in OBJECTS.values()}
    assert len(geometries) >= 10 and len(FIXTURES) >= 6 and len(HOSTS) >= 3
    assert len(TRAIN) >= 10 and any(len(t.clauses) == 2 for t in TRAIN.values())
    goal_scene = [t for t in TRAIN.values() if t.suite == "goal"]
    assert len(goal_scene) >= 3 and len({t.entities for t in goal_scene}) == 1  # one scene, several instructions
    for axis in AXES[1:]:
        assert sum(c.axis == axis for c in CELLS.values()) >= 4, axis


def test_unseen_objects_are_never_manipulated_in_training():
    trained = {t.layout.entity(c.object).type for t in TRAIN.values() for c in t.clauses}
    for cell in (c for c in CELLS.values() if c.axis == "Unseen Object" and c.name != "C4"):
        assert cell.task.layout.entity(cell.task.clauses[0].object).type not in trained, cell.name


def test_each_cell_changes_exactly_one_factor():
    for cell in CELLS.values():
        anchor = TRAIN[cell.anchor]
        a, c = anchor.clauses[0], cell.task.clauses[0]
        changed = {
            "destination": (a.destination, a.region) != (c.destination, c.region),
            "object": anchor.layout.entity(a.object).type != cell.task.layout.entity(c.object).type
            or a.object != c.object,
            "scene": anchor.host != cell.task.host,
        }
        expected = {
            "Orig": set(),
            "Target Region": {"destination"},
            "Target Object": {"object"},
            "Unseen Object": {"object"},
            "Task Scene": {"scene"},
        }[cell.axis]
        assert {k for k, v in changed.items() if v} == expected, cell.name


def test_stored_initial_states_are_what_the_fixed_seeds_give():
    stored = json.loads(cells_mod.DATA.read_text())
    assert set(stored) == set(CELLS)
    for name, cell in CELLS.items():
        assert len(stored[name]) == cells_mod.TRIALS
        for trial in (0, 17, 49):
            want = cell.task.sample(cell.seed(trial))
            got = initial_state(cell, trial)
            for entity, pose in want.poses.items():
                np.testing.assert_allclose(got.poses[entity].pos, pose.pos, atol=1e-6)
                np.testing.assert_allclose(got.poses[entity].quat, pose.quat, atol=1e-6)


@pytest.mark.parametrize("name", list(CELLS))
def test_every_cell_validates(name):
    """Stable at rest, goal false at the start, goal true once the object is placed."""
    cell = get_cell(name)
    assert validate(cell, [initial_state(cell, 0), initial_state(cell, 25)]) is None


def test_a_wider_spread_scatters_the_placements_and_keeps_them_apart():
    """`Task.sample(seed, spread)`, where the visuomotor backbone's perturbed demonstrations start:
    positions jitter `spread` times the placement's own, footprints still apart, yaw as before."""
    task = TRAIN["object_soup_basket"]
    spec = dict(task.placements)

    def offsets(spread):
        states = [task.sample(seed, spread) for seed in range(60)]
        xy = np.array([[np.subtract(s.poses[n].pos[:2], (spec[n].x, spec[n].y)) for n in spec] for s in states])
        return states, np.abs(xy).max(axis=(0, 2)) / [spec[n].jitter for n in spec]

    narrow, reach1 = offsets(1.0)
    wide, reach3 = offsets(3.0)
    assert np.all(reach1 <= 1.0 + 1e-9) and np.all(reach3 <= 3.0 + 1e-9)
    assert np.all(reach3 > 1.5), reach3   # they do reach past the task's own jitter
    assert task.sample(7).poses == task.sample(7, 1.0).poses
    for state in wide:
        xy = {n: np.asarray(state.poses[n].pos[:2]) for n in spec}
        for a, b in itertools.combinations(spec, 2):
            ra, rb = (max(task.layout.entity(n).spec.half_extents[:2]) for n in (a, b))
            assert np.linalg.norm(xy[a] - xy[b]) >= ra + rb + 0.01


def test_demonstrator_succeeds_on_training_tasks():
    results = [demonstrate(task, seed).success for task in TRAIN.values() for seed in range(5)]
    assert sum(results) / len(results) >= 0.95, f"{sum(results)}/{len(results)}"


def test_the_demonstrator_turns_one_way_where_both_ways_are_about_a_quarter_turn():
    """Near a quarter turn the sense must not follow the noise in the hand's yaw: demonstrations
    that turn either way on what cannot be seen teach a policy their mean, no turn at all."""
    for target in (math.pi / 2, -math.pi / 2, math.pi / 2 + 0.3, math.pi / 2 - 0.3, -math.pi / 2 + 0.3):
        assert {bool(turn(target, yaw) < 0) for yaw in np.linspace(-0.05, 0.05, 11)} == {True}, target
        assert all(abs(turn(target, yaw) - (target - yaw)) % math.pi < 1e-9 for yaw in (-0.05, 0.05))
    for target in (0.3, -1.0, math.pi + 0.2):  # away from a quarter turn it is the shorter way round
        assert turn(target, 0.0) == pytest.approx((target + math.pi / 2) % math.pi - math.pi / 2)


def test_a_round_object_is_grasped_in_the_frame_of_the_table_and_a_box_in_its_own():
    """A bowl's yaw cannot be seen, so the demonstrated grasp must not follow it; a box's can."""
    objects = (Entity("bowl", "object", "bowl"), Entity("box", "object", "cheese_box"))
    env = TabletopEnv(Layout("kitchen_table", objects))
    grasps = []
    for yaw in (-0.2, 0.2):
        env.reset(InitialState({"bowl": Pose.planar(0.1, 0.0, yaw), "box": Pose.planar(-0.1, 0.0, yaw)}))
        demo = Demonstrator(env, TRAIN["goal_bowl_plate"], np.random.default_rng(0))
        grasps.append([(demo._grasp_target(n)[0] - env.pose(n).pos, demo._grasp_target(n)[1]) for n in ("bowl", "box")])
    (bowl_a, box_a), (bowl_b, box_b) = grasps
    np.testing.assert_allclose(bowl_a[0], bowl_b[0], atol=2e-3)
    assert bowl_a[1] == pytest.approx(bowl_b[1], abs=1e-6)
    assert box_b[1] - box_a[1] == pytest.approx(0.4, abs=1e-3)


def test_tracking_lags_the_command():
    """A constant command moves the hand by less than its nominal step (kappa in (0, 1))."""
    env = TabletopEnv(Layout("kitchen_table", (Entity("b", "object", "block"),)))
    env.reset(InitialState({"b": Pose.planar(0.2, 0.2)}))
    ratios = []
    for _ in range(6):
        before = env.hand.pos(env.data)
        env.step(np.r_[0.6, 0, 0, 0, 0, 0, -1])
        ratios.append((env.hand.pos(env.data) - before)[0] / (0.6 * hand.POS_SCALE))
    assert 0.3 < ratios[-1] < 1.0 and ratios[0] < ratios[-1]
    assert env.model.neq == 0  # grasping is by contact alone: no weld constraints


def test_recording_round_trips(tmp_path):
    demos = [demonstrate(TRAIN["goal_bowl_plate"], 0), demonstrate(TRAIN["long_mug_plate_soup_basket"], 1, images=True)]
    path = tmp_path / "demos.hdf5"
    write(path, demos)
    back = read(path)
    assert len(back) == 2
    for a, b in zip(demos, back):
        assert (a.task, a.instruction, a.clauses, a.entities, a.success) == (
            b.task,
            b.instruction,
            b.clauses,
            b.entities,
            b.success,
        )
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.first_frame, b.first_frame)
        assert set(a.obs) == set(b.obs)
        for key in a.obs:
            np.testing.assert_array_equal(a.obs[key], b.obs[key])
    assert back[1].obs["agentview_rgb"].shape[1:] == (224, 224, 3) and "agentview_rgb" not in back[0].obs


def test_record_command_writes_a_file(tmp_path, capsys):
    out = tmp_path / "d.hdf5"
    assert sim_main(["record", "--tasks", "goal_bowl_plate,object_soup_basket", "--demos", "2", "--out", str(out)]) == 0
    demos = read(out)
    assert [d.task for d in demos] == ["goal_bowl_plate"] * 2 + ["object_soup_basket"] * 2
    assert all(d.success for d in demos)


def test_episode_client_against_a_real_openpi_server_and_through_the_proxy():
    cell = get_cell("A1")
    with start_reference_upstream() as upstream, start_proxy([upstream.url]) as proxy:
        bare = run_episode(EpisodeConfig(server=upstream.url, replan_steps=5, grounding=False, max_steps=40), cell, 0)
        proxied = run_episode(EpisodeConfig(server=proxy.url, replan_steps=5, grounding=True, max_steps=40), cell, 0)
    for record in (bare, proxied):
        assert record["steps"] == 40 and record["queries"] == 8 and record["success"] is False
    assert bare["reguide"] == [None] * 8  # a bare server adds nothing
    assert all(info["mode"] == "passthrough" and info["side_keys"] == 7 for info in proxied["reguide"])


def test_an_episode_writes_its_rollout_video_with_both_cameras_and_the_proxys_word(tmp_path):
    """`EpisodeConfig.video` (``bench --videos K``): one frame a control step, the two cameras side
    by side over a caption strip, an mp4 that ffmpeg reads back."""
    import imageio_ffmpeg

    from sim_clients.video import CAPTION_PX, caption_of

    with start_reference_upstream() as upstream, start_proxy([upstream.url]) as proxy:
        record = run_episode(EpisodeConfig(server=proxy.url, replan_steps=5, grounding=True, max_steps=12,
                                           video=str(tmp_path / "A1-0.mp4")), get_cell("A1"), 0)
    reader = imageio_ffmpeg.read_frames(record["video"])
    meta = reader.__next__()
    frames = list(reader)
    assert meta["size"] == (2 * 224, 224 + CAPTION_PX) and len(frames) == record["steps"] == 12
    assert caption_of(record["reguide"][-1]).startswith("passthrough: ") and caption_of(None).startswith("bare")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "--server", "ws://127.0.0.1:9", "--cell", "A1"], "cannot connect to ws://127.0.0.1:9"),
        (["run", "--server", "ws://127.0.0.1:9", "--cell", "Z9"], "unknown cell 'Z9'"),
        (["record", "--tasks", "nope", "--demos", "1", "--out", "/tmp/x.hdf5"], "unknown task 'nope'"),
        (["bench", "--backbone", "habitual", "--stats", "/nonexistent/s.json", "--trials", "1"], "no such file"),
    ],
)
def test_bad_input_is_a_one_line_error(argv, message, capsys):
    assert sim_main(argv) == 1
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train-backbone", "--backbone", "visuomotor", "--perturbed-spread", "0", "--out", "/tmp/x"],
         "--perturbed-spread above 0"),
        (["train-backbone", "--backbone", "visuomotor", "--referent-weight", "-1", "--out", "/tmp/x"],
         "--referent-weight at least 0"),
        (["bench", "--backbone", "habitual", "--stats", "s.json", "--trials", "0"], "--trials and --workers must be"),
    ],
)
def test_flags_out_of_range_are_a_usage_error(argv, message, capsys):
    """Exit status 2 with the usage line, as argparse gives for a malformed flag."""
    with pytest.raises(SystemExit) as usage:
        sim_main(argv)
    err = capsys.readouterr().err
    assert usage.value.code == 2 and message in err and "usage:" in err and "Traceback" not in err


def test_a_bug_is_a_traceback_not_a_user_error(monkeypatch):
    """Only the project's own errors (and the system's) become one-line messages: a KeyError from
    a bug propagates."""
    import sim_clients.commands.cells as cells

    def broken(args):
        return {}["missing"]

    monkeypatch.setattr(cells, "run", broken)
    with pytest.raises(KeyError):
        sim_main(["cells"])


def test_reading_a_missing_or_foreign_file_says_what_is_wrong(tmp_path):
    with pytest.raises(FileNotFoundError, match="no demonstrations file"):
        read(tmp_path / "missing.hdf5")
    import h5py

    with h5py.File(tmp_path / "foreign.hdf5", "w") as f:
        f.create_dataset("x", data=[1])
    with pytest.raises(ValueError, match="no 'data' group"):
        read(tmp_path / "foreign.hdf5")
