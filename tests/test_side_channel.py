"""The side channel as one typed value (docs/side-channel.md): its encoder and its parser agree
on every value (a round trip through openpi's wire), every producer builds it, and a malformed
one is refused with perception's one `GroundingError`."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception import GroundingError
from proxy import wire
from proxy.side_channel import PREFIX, Entity, SideChannel, scene_keys
from stats.model import Clause
from stats.schema import Shape

finite = st.floats(-5.0, 5.0, allow_nan=False, width=64)
positive = st.floats(0.001, 1.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
unit_quat = (st.tuples(finite, finite, finite, finite)
             .filter(lambda q: float(np.linalg.norm(q)) > 0.1)
             .map(lambda q: np.asarray(q) / np.linalg.norm(q)))
shapes = st.none() | st.builds(lambda h, a, b, f: Shape(h, (max(a, b), min(a, b)), f), positive, positive, positive,
                               st.floats(0.0, 1.0))
names = st.text("abcdefgh_/1", min_size=1, max_size=12)


@st.composite
def entities(draw) -> list[Entity]:
    out = []
    for name in draw(st.lists(names, min_size=1, max_size=6, unique=True)):
        kind = draw(st.sampled_from(("object", "fixture", "region")))
        out.append(Entity(name, kind, draw(vec3), draw(unit_quat), np.abs(draw(vec3)) + 0.001,
                          draw(st.sampled_from(("free", "slide", "hinge", "none"))), draw(shapes),
                          draw(st.none() | st.sampled_from(("plate", "basket"))), draw(st.booleans())))
    return out


@st.composite
def side_channels(draw) -> SideChannel:
    ents = draw(entities())
    pick = st.sampled_from([e.name for e in ents])
    clauses = [Clause(draw(pick), draw(pick), relation=draw(st.sampled_from(("on", "in", "push_toward"))))
               for _ in range(draw(st.integers(1, 3)))]
    joints = draw(st.none() | st.lists(finite, min_size=1, max_size=7).map(np.array))
    return SideChannel.of(draw(vec3), draw(unit_quat), draw(positive), ents, clauses,
                          draw(st.none() | names), draw(st.none() | st.integers(0, 10_000)), joints)


def assert_same(a: SideChannel, b: SideChannel) -> None:
    assert (a.episode, a.step, a.clauses, list(a.entities)) == (b.episode, b.step, b.clauses, list(b.entities))
    for x, y in ((a.ee_pos, b.ee_pos), (a.ee_quat, b.ee_quat), (a.ee_rot, b.ee_rot)):
        np.testing.assert_array_equal(x, y)
    assert a.gripper == b.gripper
    assert (a.joints is None) == (b.joints is None)
    if a.joints is not None:
        np.testing.assert_array_equal(a.joints, b.joints)
    for name, e in a.entities.items():
        f = b.entities[name]
        assert (e.name, e.kind, e.joint, e.shape, e.cls, e.half_turn) == (f.name, f.kind, f.joint, f.shape, f.cls,
                                                                          f.half_turn)
        for x, y in ((e.pos, f.pos), (e.quat, f.quat), (e.half, f.half)):
            np.testing.assert_array_equal(x, y)


@settings(max_examples=200, deadline=None)
@given(side_channels())
def test_to_wire_and_from_wire_round_trip_through_the_openpi_wire(sc):
    keys = sc.to_wire()
    assert all(k.startswith(PREFIX) for k in keys)
    back = SideChannel.from_wire(wire.unpackb(wire.packb({"prompt": "x"} | keys)))
    assert_same(sc, back)
    assert_same(back, SideChannel.from_wire(back.to_wire()))


def test_a_producer_without_a_scene_sends_its_kinematics_alone():
    sc = SideChannel.of([0.1, 0.2, 0.3], (1.0, 0.0, 0.0, 0.0), 0.04, (), (), "e", 3, [0.0, 1.0])
    assert set(sc.to_wire()) == {PREFIX + k for k in ("episode", "step", "ee_pos", "ee_quat", "joints", "gripper")}
    with pytest.raises(GroundingError, match="missing reguide/entities"):
        SideChannel.from_wire(sc.to_wire())
    assert scene_keys((), ()) == {}


def test_the_parser_names_what_is_wrong_with_the_one_grounding_error():
    good = SideChannel.of([0, 0, 0.2], (1, 0, 0, 0), 0.08,
                          [Entity("cube", "object", np.zeros(3), np.array([1.0, 0, 0, 0]), np.full(3, 0.02), "free")],
                          [Clause("cube", "cube")]).to_wire()
    for broken, why in (({PREFIX + "ee_quat": np.array([2.0, 0, 0, 0])}, "not a unit quaternion"),
                        ({PREFIX + "ee_pos": np.array([0.0, np.nan, 0])}, "3 finite numbers"),
                        ({PREFIX + "task": {"clauses": [{"object": "ghost", "destination": "cube"}]}},
                         "'ghost' is not an entity"),
                        ({PREFIX + "entities": [{"name": "cube", "pos": [0, 0], "half_extents": [1, 1, 1]}]},
                         "entity 'cube': reguide/entities.. must be 3|pos must be 3"),
                        ({PREFIX + "entities": [{"name": "cube", "pos": [0, 0, 0], "half_extents": [1, 1, 1],
                                                 "half_turn": "yes"}]},
                         "entity 'cube': half_turn must be true or false")):
        with pytest.raises(GroundingError, match=why):
            SideChannel.from_wire(good | broken)


def test_the_simulated_oracle_side_channel_is_built_as_the_type():
    from sim_clients.cells import get_cell, initial_state
    from sim_clients.env import TabletopEnv
    from sim_clients.episode import side_channel

    cell = get_cell("A1")
    env = TabletopEnv(cell.task.layout)
    env.reset(initial_state(cell, 0))
    sc = side_channel(env, cell, "A1-0", 0)
    assert isinstance(sc, SideChannel)
    assert sc.clauses == (Clause("akita_black_bowl_1", "flat_stove_1/burner"),)
    assert "flat_stove_1/burner" in sc.entities and sc.entities["flat_stove_1/burner"].kind == "region"
    assert_same(sc, SideChannel.from_wire(wire.unpackb(wire.packb(sc.to_wire()))))


@settings(max_examples=300, deadline=None)
@given(unit_quat)
def test_a_rotation_matrix_and_its_quaternion_round_trip(q):
    from perception.camera import matrix_quat, quat_matrix

    r = quat_matrix(q)
    back = np.asarray(matrix_quat(r))
    np.testing.assert_allclose(quat_matrix(back), r, atol=1e-9)
    assert back[0] >= 0 and abs(np.linalg.norm(back) - 1) < 1e-9
