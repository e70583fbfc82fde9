"""The habitual diagnostic backbone (a model of the paper's hypothesis, not a learned policy):
it binds to its scene's training task and keeps local skill, served by the real openpi server
process; bare it replays the habit, through the real proxy ReGuide rebinds it."""

from __future__ import annotations

import json

import pytest

from proxy.procs import start_proxy
from sim_clients.backbones import serve
from sim_clients.backbones.habitual import STATE_KEY, HabitualPolicy, habit_for, world_state
from sim_clients.benchmark import report
from sim_clients.cells import get_cell, initial_state
from sim_clients.env import TabletopEnv
from sim_clients.episode import EpisodeConfig, run_episode

ONE_PER_AXIS = ("A1", "B2", "C1", "D2")


@pytest.fixture(scope="module")
def habitual():
    with serve("habitual", 10).wait_healthy(60) as server:
        yield server


@pytest.fixture(scope="module")
def stats_path(sim_recording):
    """Statistics mined from 5 demonstrations of every training task (enough for every class)."""
    return sim_recording / "stats.json"


def test_the_habit_is_the_training_task_of_the_scene_nearest_the_prompt():
    def habit(cell: str) -> str:
        c = get_cell(cell)
        return habit_for(c.instruction, {e.name for e in c.task.entities}).name

    assert habit("O2") == "goal_bowl_plate"  # the training task itself
    assert habit("A1") == "spatial_center_bowl_plate"  # a new destination: the trained one is the habit
    assert habit("B2") == "goal_cheese_stove"  # the cheese's own training task
    assert habit("D2") == "goal_bowl_stove"  # a new host scene: that scene's task, not the moved object's


def test_without_the_simulator_state_it_says_what_it_needs():
    with pytest.raises(ValueError, match=STATE_KEY):
        HabitualPolicy(10).infer({"prompt": "put the bowl on the plate"})


def test_local_skill_grasps_whatever_object_the_hand_is_over():
    """Over the cream cheese in its grasp yaw, the habit (the bowl) gives way to the local skill."""
    cell = get_cell("O2")  # habit: the bowl to the plate
    env = TabletopEnv(cell.task.layout)
    env.reset(initial_state(cell, 0))
    policy = HabitualPolicy(10)
    state = world_state(env)
    cheese = next(o for o in state["objects"] if o["name"] == "cream_cheese_1")
    habit = habit_for(cell.instruction, {e.name for e in cell.task.entities})
    far = policy.goal(state, habit)
    state["tcp"] = [cheese["pos"][0], cheese["pos"][1], cheese["pos"][2] + 0.06]
    state["yaw"] = cheese["yaw"]
    near = policy.goal(state, habit)
    assert abs(far.pos[0] - cheese["pos"][0]) > 0.03  # it was going elsewhere
    assert abs(near.pos[0] - cheese["pos"][0]) < 0.005 and near.pos[2] < state["tcp"][2]  # now it descends onto it


def test_bare_it_succeeds_on_its_training_task_and_fails_on_each_axis(habitual):
    config = EpisodeConfig(server=habitual.url, replan_steps=5, grounding=False, diagnostic=True)
    record = run_episode(config, get_cell("O2"), 0)
    assert record["success"]
    _, over, beyond = record["closes"][0]   # the report's close site: at the bowl, below its rim
    assert beyond == 0.0 and -0.05 < over < 0 and report._close_site(record["closes"][0]) == "at it"
    failed = {c: not run_episode(config, get_cell(c), 0)["success"] for c in ONE_PER_AXIS}
    assert all(failed.values()), failed


def test_reguide_rebinds_it_on_each_axis(habitual, stats_path):
    with start_proxy([habitual.url], extra=["--stats", str(stats_path), "--replan-steps", "5"]) as proxy:
        config = EpisodeConfig(server=proxy.url, replan_steps=5, grounding=True, diagnostic=True)
        results = {c: run_episode(config, get_cell(c), 0) for c in ONE_PER_AXIS}
    assert all(r["success"] for r in results.values()), {c: r["failure_stage"] for c, r in results.items()}


def test_its_pushes_bare_and_guided_through_the_proxy(habitual, stats_path):
    """U1, U2 in closed loop: bare, its push habit succeeds on the push task (O9) and pushes
    the trained block toward the trained zone in the push cells A5 and B5; through the real
    proxy with guidance on, both succeed, and O9 still needs no transport."""
    bare = EpisodeConfig(server=habitual.url, replan_steps=5, grounding=False, diagnostic=True)
    push = run_episode(bare, get_cell("O9"), 0)
    assert push["success"] and "closes" not in push   # a push has no grasp whose close site to record
    assert not any(run_episode(bare, get_cell(c), 0)["success"] for c in ("A5", "B5"))
    with start_proxy([habitual.url], extra=["--stats", str(stats_path), "--replan-steps", "5"]) as proxy:
        config = EpisodeConfig(server=proxy.url, replan_steps=5, grounding=True, diagnostic=True)
        results = {c: run_episode(config, get_cell(c), 0) for c in ("O9", "A5", "B5")}
    assert all(r["success"] for r in results.values()), {c: r["failure_stage"] for c, r in results.items()}
    started = {c: [i["cause"] for i in r["reguide"] if "started" in i.get("event", "")] for c, r in results.items()}
    assert not started["O9"] and started["A5"] and started["B5"], started
    assert any(i.get("phase") == "pushing" for i in results["A5"]["reguide"])


def test_an_episode_runs_guided_on_perception_through_the_proxy(habitual, stats_path):
    """The grounding issue: the side channel from the perception grounding (registration from
    the agent-view RGB-D, the held object carried with the hand), no simulator state read for
    it; through the real proxy the habit is rebound on a Target Object cell as with the oracle."""
    with start_proxy([habitual.url], extra=["--stats", str(stats_path), "--replan-steps", "5"]) as proxy:
        config = EpisodeConfig(server=proxy.url, replan_steps=5, grounding="perception:geometric", diagnostic=True)
        record = run_episode(config, get_cell("B2"), 0)
    assert record["success"] and record["registrations"] >= 2, record["failure_stage"]
    assert any("wrong destination" in i.get("cause", "") for i in record["reguide"] if i)


def test_the_tolerance_floor_raises_only_the_horizontal_tolerances_below_it(stats_path):
    """The grounding's measured horizontal error floors every horizontal tolerance the
    demonstrations set lower (r_e, the release tolerance, the carry radius); the others stay."""
    from stats.errors import StatsError
    from stats.schema import load

    stats = load(stats_path)
    floor = 0.02
    up = stats.floored(floor)
    for a, b in zip(stats.slices, up.slices):
        assert b.lateral_tolerance == (None if a.lateral_tolerance is None else max(a.lateral_tolerance, floor))
        assert b.posture_tolerance == a.posture_tolerance
    for k, c in stats.classes.items():
        assert up.classes[k].carry_radius == (None if c.carry_radius is None else max(c.carry_radius, floor))
        assert up.classes[k].release_tolerance == max(c.release_tolerance, floor) or c.release_tolerance is None
    assert any(a.lateral_tolerance < floor for a in stats.slices if a.lateral_tolerance)
    with pytest.raises(StatsError, match="non-negative length"):
        stats.floored(-0.01)
    from proxy.config import ProxyConfig
    from proxy.errors import ConfigError

    for bad in ({"tolerance_floor": 0.02}, {"tolerance_floor": -0.01, "stats": str(stats_path)}):
        with pytest.raises(ConfigError, match="--tolerance-floor"):
            ProxyConfig(upstreams=("ws://localhost:1",), **bad)


def test_a_run_record_and_its_benchmark_record_are_episode_records_and_read_back(habitual, tmp_path):
    """One episode loop (`sim_clients.loop`) for both worlds; its typed record is what a
    benchmark logs and reads back (a torn last line dropped, another bad line named)."""
    from sim_clients.errors import SimInputError
    from sim_clients.loop import REQUIRED, read_log, summarised

    config = EpisodeConfig(server=habitual.url, replan_steps=5, grounding=False, diagnostic=True)
    record = run_episode(config, get_cell("O2"), 0)
    assert REQUIRED <= set(record) and record["grounding"] == "none" and len(record["reguide"]) == record["queries"]
    logged = summarised(record, "bare")
    assert "reguide" not in logged and logged["method"] == "bare" and logged["timeline"] == []  # bare: no maps
    log = tmp_path / "episodes.jsonl"
    log.write_text(json.dumps(logged) + "\n" + json.dumps(logged)[:40])
    assert read_log(log) == [logged]
    log.write_text(json.dumps({"cell": "O2"}) + "\n")
    with pytest.raises(SimInputError, match="line 1: not an episode record .*axis"):
        read_log(log)
