"""Push guidance (U1, U2; the guidance-core issue, item 5): the push statistics mined from the
simulator's push demonstrations, the push frame and target, the direction-mismatch scenarios
(they fire and stay silent when they should), the transport along the line and the push's
completion, all through the engine's public API."""

from __future__ import annotations

import json

import numpy as np
import pytest

from proxy.guidance import PROFILES, GuidanceConfig, GuidanceEngine
from proxy.guidance import push as P
from proxy.guidance import target as tgt
from proxy.side_channel import SideChannel
from sim_clients.record import demonstrations, write
from sim_clients.tasks import TRAIN
from stats.geometry import rear
from stats.mine import mine
from stats.readers import read
from stats.schema import Stats

parse = SideChannel.from_wire

PROFILE = PROFILES["delta-eef"]
BLOCK_HALF = (0.02, 0.02, 0.02)   # the catalog's block: a 4 cm cube


@pytest.fixture(scope="module")
def stats(tmp_path_factory) -> Stats:
    """Statistics of 6 push demonstrations and 4 of a pick-and-place task (grasps are needed)."""
    path = tmp_path_factory.mktemp("push") / "demos.hdf5"
    tasks = [TRAIN["push_block_zone"], TRAIN["goal_bowl_plate"]]
    write(path, list(demonstrations(tasks[:1], 6)) + list(demonstrations(tasks[1:], 4, first_index=1)))
    return Stats.from_json(json.loads(json.dumps(mine(read(path)))))


def _side(ee, block=(0.0, -0.1, 0.02), step=10, zone=(0.22, -0.1, 0.0)) -> dict:
    """A push scene: the block, the trained zone ahead of it (+y) and the instructed one at `zone`."""
    ent = [
        {"name": "wooden_block_1", "kind": "object", "pos": np.asarray(block, float), "quat": np.array([1.0, 0, 0, 0]),
         "half_extents": np.array(BLOCK_HALF), "joint": "free",
         "shape": {"height": 0.04, "widths": [0.04, 0.04], "top_fill": 1.0}},
        {"name": "target_zone_1/zone", "kind": "region", "pos": np.array([0.0, 0.12, 0.03]),
         "quat": np.array([1.0, 0, 0, 0]), "half_extents": np.array([0.05, 0.05, 0.03]), "joint": "none",
         "class": "zone"},
        {"name": "target_zone_2/zone", "kind": "region", "pos": np.asarray(zone, float) + [0, 0, 0.03],
         "quat": np.array([1.0, 0, 0, 0]), "half_extents": np.array([0.05, 0.05, 0.03]), "joint": "none",
         "class": "zone"},
    ]
    return {"reguide/episode": "p1", "reguide/step": step, "reguide/ee_pos": np.asarray(ee, float),
            "reguide/ee_quat": np.array([1.0, 0, 0, 0]), "reguide/gripper": np.array([0.0]), "reguide/entities": ent,
            "reguide/task": {"clauses": [{"object": "wooden_block_1", "destination": "target_zone_2/zone",
                                          "relation": "push_toward"}]}}


def _rows(engine, start, goal, rows=10):
    """A chunk whose rows move the hand from `start` to `goal` under the engine's gains, closed."""
    out = np.zeros((rows, 7))
    out[:, :3] = np.clip((np.asarray(goal) - np.asarray(start)) / rows / (engine.kappa_p * PROFILE.pos_scale), -1, 1)
    out[:, 6] = 1.0
    return out


def _target(stats, side) -> tgt.Target:
    g = parse(side)
    line = P.Line.of(g.entities["wooden_block_1"].pos, g.entities["target_zone_2/zone"])
    return P.target(line, g.entities["wooden_block_1"], stats.push, g.ee_rot)


def test_U1_the_push_statistics_are_those_of_the_demonstrator(stats):
    """The demonstrator closes the hand, sets it down 3 cm behind the block's widest side on the
    line to the zone, at 30 % of its half-height under its centre, turned to the line, and
    pushes until the block's centre is within 1 cm of the zone's."""
    p = stats.push
    assert p.demos == 6 and stats.type("block").pushed == 6 and stats.type("block").demos == 0
    assert 0.02 <= p.gap <= 0.045 and abs(p.lateral) < 0.005 and abs(p.yaw) < 0.05
    assert 0.005 <= p.height <= 0.02 and p.grip == 1.0 and 0.1 < p.hover < 0.3
    assert 0.18 <= p.displacement[1] <= 0.26 and p.displacement[0] <= p.displacement[1] <= p.displacement[2]
    assert -0.02 <= p.end_offset[0] <= p.end_offset[1] <= p.end_offset[2]


def test_U1_the_push_target_lies_behind_the_object_on_the_instructed_line(stats):
    side = _side((0.0, -0.1, 0.25))
    t = _target(stats, side)
    # the instructed zone is at +x: the target is behind the block's -x face, turned to yaw 0 (or a half turn)
    assert t.pos[0] == pytest.approx(-rear(np.array(BLOCK_HALF), np.eye(3)) - stats.push.gap, abs=1e-9)
    assert abs(t.pos[1] + 0.1 - stats.push.lateral) < 1e-9 and t.pos[2] == pytest.approx(stats.push.height)
    assert abs(np.sin(np.arctan2(t.rot[1, 0], t.rot[0, 0]) - stats.push.yaw)) < 1e-9


def test_U2_setting_down_behind_the_object_on_the_instructed_line_triggers_nothing(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    ee = (-0.07, -0.1, 0.12)
    side = _side(ee)
    engine.observe(side)
    d = engine.on_chunk(_rows(engine, ee, _target(stats, side).pos))
    assert d.info["mode"] == "policy", d.info


def test_U2_setting_down_on_the_far_side_of_the_object_is_a_direction_mismatch(stats):
    """The policy comes down behind the block for the trained zone (+y), which for the
    instructed one (+x) is beside it: a transport to the pre-contact configuration on the line."""
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    ee = (0.0, -0.16, 0.12)
    side = _side(ee)
    engine.observe(side)
    d = engine.on_chunk(_rows(engine, ee, (0.0, -0.155, 0.01)))
    assert d.info["mode"] == "transport" and "direction mismatch" in d.info["cause"] and "(U2)" in d.info["cause"]
    assert engine.transport.push and np.allclose(engine.transport.target.pos, _target(stats, side).pos)


def _pushing(stats, engine, behind=0.04):
    """An engine whose policy has begun to push the block (moved 1 cm along +x, the hand behind it)."""
    t = _target(stats, _side((0.0, -0.1, 0.25)))
    ee = np.r_[t.pos[0] + 0.01, t.pos[1], t.pos[2]]
    side = _side(ee, block=(0.01, -0.1, 0.02))
    engine.observe(_side((0.0, -0.1, 0.25), step=0))   # at rest
    engine.on_chunk(_rows(engine, (0.0, -0.1, 0.25), (0.0, -0.1, 0.25)))
    d = engine.observe(side)
    assert engine.phase.value == "pushing" and d.query
    return side, ee


def test_U2_a_push_along_the_instructed_line_triggers_nothing(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side, ee = _pushing(stats, engine)
    for k in range(stats.config.n_consecutive + 1):
        d = engine.on_chunk(_rows(engine, ee, ee + [0.1, 0.0, 0.0]))
        assert d.info["mode"] == "policy" and engine.transport is None
        engine.observe(side | {"reguide/step": 20 + 5 * k})


def test_U2_a_push_that_leaves_the_line_for_n_chunks_starts_a_transport_along_it(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side, ee = _pushing(stats, engine)
    toward_trained = ee + [0.0, 0.12, 0.0]   # toward the trained zone (+y)
    for k in range(stats.config.n_consecutive):
        d = engine.on_chunk(_rows(engine, ee, toward_trained))
        if k < stats.config.n_consecutive - 1:
            assert d.info["mode"] == "policy"  # kept on the line meanwhile
            pred = ee + engine.kappa_p * PROFILE.pos_scale * d.chunk[:, :3].sum(axis=0)
            assert abs(pred[1] - ee[1]) <= stats.push.band + 1e-6
            engine.observe(side | {"reguide/step": 20 + 5 * k})
    assert d.info["mode"] == "transport" and "direction mismatch" in d.info["cause"]
    assert engine.phase.value == "push transport"
    path = ee + np.cumsum(engine.kappa_p * PROFILE.pos_scale * d.chunk[:, :3], axis=0)
    assert np.all(np.diff(path[:, 0]) >= -1e-9) and path[-1, 0] > ee[0] + 0.05    # forward along +x
    assert np.all(np.abs(path[:, 1] + 0.1 - stats.push.lateral) <= stats.push.band)  # on the line
    assert np.all(np.linalg.norm(np.diff(np.vstack([ee, path]), axis=0), axis=1) <= stats.push.step + 1e-9)


def test_U2_a_pushed_object_read_as_in_the_closed_hand_is_not_a_grasp(stats):
    """Found by the perception grounding on A5: pushing with closed fingers, the hand's TCP came
    within the block's box, so the contact reader saw it held. A push clause's object is never
    grasped: the push transport goes on (it used to end in an illegal push transport -> carry
    transition, a failed request)."""
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side, ee = _pushing(stats, engine)
    for k in range(stats.config.n_consecutive):
        d = engine.on_chunk(_rows(engine, ee, ee + [0.0, 0.12, 0.0]))
        if d.info["mode"] == "policy":
            engine.observe(side | {"reguide/step": 20 + 5 * k})
    assert engine.phase.value == "push transport"
    for k in range(3):   # the block read in the hand, lifted with it
        up = ee + [0.0, 0.0, 0.02 * (k + 1)]
        d = engine.observe(_side(up, block=up - [0.0, 0.0, 0.01], step=60 + 5 * k))
    assert engine.phase.value in ("push transport", "pushing") and d.info.get("mode") != "passthrough"


def test_U2_the_push_completes_where_the_demonstrations_stopped_the_object(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side, ee = _pushing(stats, engine)
    engine.on_chunk(_rows(engine, ee, ee + [0.1, 0.0, 0.0]))
    there = (0.22 + stats.push.end_offset[1], -0.1, 0.02)
    for k in range(stats.config.n_consecutive):
        d = engine.observe(_side(ee, block=there, step=30 + 5 * k))
        if k < stats.config.n_consecutive - 1:
            engine.on_chunk(_rows(engine, ee, ee))
    assert d.info["cause"] == "clause done" and engine.phase.value == "done"


def test_U2_after_a_push_hand_back_a_chunk_that_slides_across_the_line_gets_the_push_transport(stats):
    """Found by the learned backbone on A5: handed back behind the block on the instructed line,
    it slid the hand along its trained push direction (+y), past the block, which never moved.
    The push stage begins at the hand-back, so that drift is a direction mismatch (U2)."""
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    ee = (0.0, -0.16, 0.12)
    side = _side(ee)
    engine.observe(side)
    engine.on_chunk(_rows(engine, ee, (0.0, -0.155, 0.01)))   # sets down beside it: a transport
    target = engine.transport.target
    d = engine.observe(_side(target.pos, step=15) | {"reguide/ee_quat": _quat_of(target.rot)})
    assert "hand-back" in d.info["cause"] and engine.phase.value == "pushing"
    for k in range(stats.config.n_consecutive):
        d = engine.on_chunk(_rows(engine, target.pos, target.pos + [0.0, 0.02, 0.0]))  # across, not along
        if d.info["mode"] == "policy":
            engine.observe(_side(target.pos, step=20 + 5 * k) | {"reguide/ee_quat": _quat_of(target.rot)})
    assert d.info["mode"] == "transport" and "direction mismatch: the push" in d.info["cause"]


def _quat_of(rot: np.ndarray) -> np.ndarray:
    w = np.sqrt(max(1e-12, 1 + np.trace(rot))) / 2
    return np.array([w, (rot[2, 1] - rot[1, 2]) / (4 * w), (rot[0, 2] - rot[2, 0]) / (4 * w),
                     (rot[1, 0] - rot[0, 1]) / (4 * w)])
