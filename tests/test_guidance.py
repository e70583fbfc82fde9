"""The guidance core, fed inputs and checked outputs (no network). Test names carry the
mechanism ids the paper's mechanisms carry in the code."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from proxy.guidance import PROFILES, GuidanceConfig, GuidanceEngine
from proxy.guidance import target as tgt
from proxy.guidance.commit import Box, committed, policy_referent
from proxy.guidance.identity import TypeTable
from proxy.guidance.phases import Phase
from proxy.guidance.predict import endpoint
from proxy.guidance.transport import clamp_to_envelope
from proxy.procs import start_proxy, start_reference_upstream
from sim_clients.cells import get_cell
from sim_clients.episode import EpisodeConfig, run_episode
from sim_clients.record import demonstrate, write
from sim_clients.tasks import TRAIN
from stats.mine import MiningConfig, mine
from stats.readers import read
from stats.schema import Shape, SliceStats, Stats, TypeStats
from stats.synthetic import SyntheticTruth, make_demos

PROFILE = PROFILES["delta-eef"]
TRUTH = SyntheticTruth()
BOX = {"height": 0.04, "widths": [0.08, 0.04], "top_fill": 1.0}
DEMO_POSTURE = np.array(
    [np.cos(TRUTH.grasp_yaw / 2), 0.0, 0.0, np.sin(TRUTH.grasp_yaw / 2)]
)  # the grasp yaw, box at yaw 0


@pytest.fixture(scope="module")
def stats() -> Stats:
    return Stats.from_json(mine(make_demos(30), MiningConfig(pos_scale=TRUTH.pos_scale, rot_scale=TRUTH.rot_scale)))


def _entity(name, pos, half=(0.04, 0.02, 0.02), kind="object", shape=BOX, joint="free", cls=None):
    e = {
        "name": name,
        "kind": kind,
        "pos": np.asarray(pos, float),
        "quat": np.array([1.0, 0, 0, 0]),
        "half_extents": np.asarray(half, float),
        "joint": joint,
    }
    if shape is not None:
        e["shape"] = shape
    if cls is not None:
        e["class"] = cls
    return e


def _side(ee=(0.0, -0.2, 0.25), box1=(0.1, 0.0, 0.02), box2=(-0.15, 0.0, 0.02), episode="e1", shape1=BOX, grip=0.08):
    return {
        "reguide/episode": episode,
        "reguide/step": 10,
        "reguide/ee_pos": np.asarray(ee, float),
        "reguide/ee_quat": np.array([1.0, 0, 0, 0]),
        "reguide/gripper": np.array([grip]),
        "reguide/entities": [
            _entity("box_1", box1, shape=shape1),
            _entity("box_2", box2),
            _entity("dish_1", (0.15, 0.2, 0.006), (0.08, 0.08, 0.006), "fixture", None, cls="dish"),
        ],
        "reguide/task": {"clauses": [{"object": "box_1", "destination": "dish_1", "relation": "on"}]},
    }


def _toward(engine, ee, goal, rows=10):
    """A chunk whose rows carry the hand from `ee` to `goal` under the engine's gains."""
    step = (np.asarray(goal) - np.asarray(ee)) / rows / (engine.kappa_p * PROFILE.pos_scale)
    chunk = np.zeros((rows, 7))
    chunk[:, :3] = np.clip(step, -1, 1)
    chunk[:, 6] = -1
    return chunk


def test_S2_endpoint_sums_the_remainder_with_gains():
    chunk = np.tile([0.5, 0, -0.2, 0, 0, 0.4, -1], (10, 1))
    q, r = endpoint(np.zeros(3), np.eye(3), chunk, PROFILE, 0.6, 0.5)
    np.testing.assert_allclose(q, 10 * 0.6 * 0.05 * np.array([0.5, 0, -0.2]))
    assert Rotation.from_matrix(r).as_rotvec()[2] == pytest.approx(10 * 0.5 * 0.5 * 0.4)


def test_S3_commitment_needs_two_axes_inside():
    b = Box("b", np.zeros(3), np.array([0.05, 0.05, 0.05]), rho=0.03)
    far = np.array([0.0, 0.0, 0.3])
    assert committed(b, far, np.array([0.0, 0.0, 0.07]), 0.004)  # x, y inside, z 2 cm off and closer
    assert not committed(b, far, np.array([0.0, 0.0, 0.1]), 0.004)  # 5 cm off: beyond rho
    assert not committed(b, far, np.array([0.1, 0.0, 0.07]), 0.004)  # two axes outside
    assert not committed(b, np.array([0.0, 0.0, 0.06]), np.array([0.0, 0.0, 0.07]), 0.004)  # moving away
    assert committed(b, far, np.array([0.0, 0.0, 0.053]), 0.004)  # within epsilon of the box: inside
    boxes = [b, Box("c", np.array([0.3, 0, 0]), np.array([0.05] * 3), 0.03)]
    assert policy_referent(boxes, far, np.array([0.0, 0.0, 0.07]), 0.004) == "b"
    assert policy_referent(boxes, far, np.array([0.2, 0.2, 0.2]), 0.004) is None


def test_G2_identity_by_geometry_not_name(stats):
    types = stats.types
    assert TypeTable(types, 0.004).identify(Shape(**BOX), np.zeros(3)).seen
    tall = Shape(0.12, (0.09, 0.04), 1.0)
    ident = TypeTable(types, 0.004).identify(tall, np.zeros(3))
    assert ident.type == "box" and not ident.seen and ident.distance > 0


def test_S4_chunk_heading_to_a_habitual_object_triggers_a_transport(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side = _side()
    assert engine.observe(side).query
    d = engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06)))
    assert d.info["mode"] == "transport" and "wrong binding" in d.info["cause"] and "box_2" in d.info["cause"]
    assert d.info["transports_left"] == stats.config.transports_per_stage - 1
    assert d.chunk.shape == (10, 7) and np.all(d.chunk[:, 6] == PROFILE.grip_open)


def test_S4_chunk_heading_to_the_instructed_object_triggers_nothing(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side = _side() | {"reguide/ee_quat": DEMO_POSTURE}  # already turned as the demonstrations are
    engine.observe(side)
    chunk = _toward(engine, side["reguide/ee_pos"], (0.1, 0.0, 0.06))
    d = engine.on_chunk(chunk)
    assert d.info["mode"] == "policy" and d.info["referent"] == "box_1"
    g = stats.globals
    np.testing.assert_allclose(d.chunk, clamp_to_envelope(chunk, g.envelope_approach, g.envelope_rot, PROFILE))


def test_S6_approaching_without_the_demonstrated_posture_triggers_a_transport(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side = _side()  # the hand is not turned to the grasp yaw, and the chunk does not turn it
    engine.observe(side)
    d = engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (0.1, 0.0, 0.06)))
    assert d.info["mode"] == "transport" and "posture" in d.info["cause"]
    assert np.any(d.chunk[:, 5] != 0)  # the transport turns the hand


def test_S7_no_progress_for_N_steps_triggers_a_transport(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    n = int(stats.globals.N)
    hold = np.zeros((10, 7))
    hold[:, 6] = -1
    for k in range(0, n + 10, 5):  # the hand hovers in place, far from anything
        side = _side(ee=(0.0, -0.2, 0.25)) | {"reguide/step": 10 + k, "reguide/ee_quat": DEMO_POSTURE}
        engine.observe(side)
        d = engine.on_chunk(hold)
        if d.info["mode"] == "transport":
            break
    assert "failure to bind" in d.info["cause"] and k >= n


def test_G9_after_a_hand_back_the_descent_stays_in_the_corridor(stats):
    engine, side = _wrong_binding_transport(stats)
    target = engine.transport.target
    d, ee, rot = _run_transport(engine, side)
    sideways = _toward(engine, ee, ee + [0.1, 0.0, -0.05])  # the policy drifts 10 cm off the axis
    q = Rotation.from_matrix(rot).as_quat()
    engine.observe(side | {"reguide/ee_pos": ee, "reguide/ee_quat": np.r_[q[3], q[:3]]})
    out = engine.on_chunk(sideways)
    pos = ee.copy()
    for row in out.chunk:
        pos = pos + engine.kappa_p * PROFILE.pos_scale * row[:3]
        d = pos - target.pos
        lateral = d - (d @ target.rot[:, 2]) * target.rot[:, 2]
        assert np.linalg.norm(lateral) <= target.lateral + 1e-6


def _wrong_binding_transport(stats):
    """An engine whose policy headed for the habitual box_2, so that a transport runs (S4)."""
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side = _side()
    engine.observe(side)
    engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06)))
    assert engine.transport is not None
    return engine, side


def _run_transport(engine, side, replan=5, limit=40):
    """Execute transport chunks as the hand would (Eq. 2 motion), until the engine hands back."""
    ee, rot = np.asarray(side["reguide/ee_pos"], float), Rotation.identity()
    for _ in range(limit):
        d = engine.observe(side | {"reguide/ee_pos": ee, "reguide/ee_quat": _wxyz(rot)})
        mat = rot.as_matrix()
        if d.query:
            return d, ee, mat
        for row in d.chunk[:replan]:
            ee = ee + engine.kappa_p * PROFILE.pos_scale * row[:3]
            rot = Rotation.from_rotvec(engine.kappa_r * PROFILE.rot_scale * row[3:6]) * rot
            assert np.linalg.norm(engine.kappa_p * PROFILE.pos_scale * row[:3]) <= engine.s + 1e-9
    raise AssertionError("the transport never handed back")


def _wxyz(rot):
    q = rot.as_quat()
    return np.r_[q[3], q[:3]]


def test_G6_G8_transport_lands_in_the_precontact_set_and_hands_back(stats):
    engine, side = _wrong_binding_transport(stats)
    target = engine.transport.target
    d, ee, rot = _run_transport(engine, side)
    assert "hand-back" in d.info["cause"] and d.info["event"] == "transport landed"
    assert tgt.in_precontact(target, ee, rot) and engine.transport is None
    # G3: the target is the demonstrated grasp point raised by the entry altitude, yaw from the slice
    grasp = np.array([0.1, 0.0, 0.04]) + np.asarray(TRUTH.grasp_offset)
    np.testing.assert_allclose(target.pos[:2], grasp[:2], atol=2e-3)
    assert target.pos[2] == pytest.approx(0.04 + stats.type("box").entry_altitude, abs=1e-6)


def test_G10_a_grasp_dissolves_the_transport(stats):
    engine, side = _wrong_binding_transport(stats)
    assert engine.transport is not None
    engine.observe(_side(ee=(0.1, 0.0, 0.03)))  # the hand at the box, which rests
    d = engine.observe(_side(ee=(0.1, 0.0, 0.1), box1=(0.1, 0.0, 0.09)))  # both lifted together: held (P3)
    assert d.query and engine.transport is None and "premise changed" in d.info.get("event", "")
    assert d.info["stage"] == "carry 0"


def test_G10_no_progress_dissolves_and_the_budget_holds(stats):
    """Two transports per stage, the second only with a completion certificate (G10, G11)."""
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side = _side() | {"reguide/ee_quat": DEMO_POSTURE}
    engine.observe(side)
    wrong = _toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06))
    d = engine.on_chunk(wrong)
    assert d.info["mode"] == "transport"
    while engine.transport is not None:  # the hand never moves: the transport stalls and dissolves
        d = engine.observe(side)
    assert "no progress" in d.info["cause"]
    d = engine.on_chunk(wrong)
    assert d.info["mode"] == "policy" and "needs a completion certificate" in d.info["cause"]
    hold = np.zeros((10, 7))
    n = int(stats.globals.N)
    for k in range(0, 3 * n + 20, 5):  # no progress for N steps: a certificate, and the second transport
        engine.observe(side | {"reguide/step": 100 + k})
        d = engine.on_chunk(hold)
        if d.info["mode"] == "transport":
            break
    assert "failure to bind" in d.info["cause"] and engine.budget == 0
    while engine.transport is not None:
        engine.observe(side)
    d = engine.on_chunk(wrong)
    assert d.info["mode"] == "policy" and "budget spent" in d.info["cause"]


def test_S8_unseen_object_is_guided_at_the_first_decision(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side = _side(shape1={"height": 0.12, "widths": [0.09, 0.04], "top_fill": 1.0})
    engine.observe(side)
    d = engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (0.1, 0.0, 0.2)))
    assert d.info["mode"] == "transport" and "unseen" in d.info["cause"] and d.info["seen"] is False


def test_a_new_episode_resets_the_session(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    engine.observe(_side())
    engine.on_chunk(_toward(engine, (0.0, -0.2, 0.25), (-0.15, 0.0, 0.06)))
    assert engine.budget == 1
    engine.observe(_side(episode="e2"))
    assert engine.budget == 2 and engine.transport is None


@pytest.mark.parametrize(
    "broken, reason",
    [
        ({}, "missing reguide/ee_pos"),
        ({"reguide/ee_quat": np.zeros(4)}, "not a unit quaternion"),
        ({"reguide/ee_pos": np.array([np.nan, 0, 0])}, "finite"),
        ({"reguide/task": {"clauses": [{"object": "ghost", "destination": "dish_1"}]}}, "'ghost' is not an entity"),
        ({"reguide/entities": "nope"}, "missing reguide/entities"),
    ],
)
def test_bad_grounding_passes_the_chunk_through_with_a_reason(stats, broken, reason):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side = _side() | broken if broken else {}
    d = engine.observe(side)
    assert d.query and d.info["mode"] == "passthrough" and reason in d.info["cause"]
    chunk = np.random.default_rng(0).uniform(-1, 1, (10, 7)).astype(np.float32)
    out = engine.on_chunk(chunk)
    assert out.chunk is chunk and out.info["mode"] == "passthrough"


finite = st.floats(-5, 5, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(
    rows=st.integers(1, 20),
    dtype=st.sampled_from([np.float32, np.float64]),
    values=st.lists(st.one_of(finite, st.just(np.nan), st.just(np.inf), st.just(-np.inf)), min_size=7, max_size=7),
    ee=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(0.0, 0.4)),
    habitual=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)),
)
def test_safety_same_shape_and_dtype_never_nan_never_beyond_bounds(stats, rows, dtype, values, ee, habitual):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side = _side(ee=ee, box2=(habitual[0], habitual[1], 0.02))
    for _ in range(3):
        d = engine.observe(side)
        if d.query:
            chunk = np.tile(np.asarray(values, dtype=dtype), (rows, 1))
            d = engine.on_chunk(chunk)
        assert d.chunk.shape == (rows, 7) and d.chunk.dtype == dtype
        assert np.all(np.isfinite(d.chunk))
        command = np.linalg.norm(d.chunk[:, :3].astype(float), axis=1)
        if d.info["mode"] == "transport":  # G6: the expected step within s
            assert np.all(command * engine.kappa_p * PROFILE.pos_scale <= engine.s * (1 + 1e-5) + 1e-9)
        elif d.info["mode"] != "passthrough":  # G12: the command within the demonstrated envelope
            g = stats.globals
            assert np.all(
                command <= (g.envelope_carry if engine.carrying else g.envelope_approach) * (1 + 1e-5) + 1e-9
            )
            assert np.all(
                np.linalg.norm(d.chunk[:, 3:6].astype(float), axis=1) <= g.envelope_rot * (1 + 1e-5) + 1e-9
            )


def test_closed_loop_in_the_simulator_through_the_proxy_with_guidance(tmp_path):
    """A recombined cell (C2: an unseen book on the plate) driven by the episode client
    through the proxy, with guidance on, to the real openpi server process: the unseen object
    gets a transport at the first decision (S8), which lands and hands back (G8)."""
    demos = tmp_path / "demos.hdf5"
    write(demos, [demonstrate(task, seed) for task in TRAIN.values() for seed in range(3)])
    stats_path = tmp_path / "stats.json"
    stats_path.write_text(json.dumps(mine(read(demos))))
    trace = tmp_path / "trace"
    with (
        start_reference_upstream() as upstream,
        start_proxy([upstream.url], extra=["--stats", str(stats_path), "--trace-dir", str(trace)]) as proxy,
    ):
        record = run_episode(EpisodeConfig(server=proxy.url, replan_steps=5, grounding=True, max_steps=120),
                             get_cell("C2"), 0)
    infos = record["reguide"]
    assert infos[0]["scene"] == get_cell("C2").task.host  # S1: the first frame retrieves its training scene
    assert infos[0]["mode"] == "transport" and "unseen" in infos[0]["cause"] and infos[0]["seen"] is False
    assert any("transport landed" in i.get("event", "") for i in infos), [i["cause"] for i in infos]
    assert all(i["mode"] in ("transport", "policy") for i in infos)
    lines = [json.loads(line) for f in trace.glob("*.jsonl") for line in f.read_text().splitlines()]
    assert len(lines) == len(infos) and lines[0]["event"].startswith("transport started")


def test_S7_a_hand_that_touched_the_object_and_left_is_watched_again(stats):
    """Contact holds the S7 counter only while it lasts: a failed grasp followed by hovering
    far away still ends in a failure-to-bind transport."""
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    n = int(stats.globals.N)
    hold = np.zeros((10, 7))
    hold[:, 6] = -1
    engine.observe(_side(ee=(0.1, 0.0, 0.03)) | {"reguide/ee_quat": DEMO_POSTURE})  # at the object
    assert engine.touched
    engine.on_chunk(hold)
    for k in range(5, n + 20, 5):  # then away from it, hovering
        engine.observe(_side(ee=(0.0, -0.2, 0.25)) | {"reguide/step": 10 + k, "reguide/ee_quat": DEMO_POSTURE})
        d = engine.on_chunk(hold)
        if d.info["mode"] == "transport":
            break
    assert not engine.touched and "failure to bind" in d.info["cause"] and k >= n


def test_P3_a_resting_object_far_under_a_hand_at_rest_is_not_held(stats):
    """Both still keep their offset; held also needs the object within the hand's reach."""
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    engine.observe(_side(ee=(0.1, 0.0, 0.05), episode="c1"))
    engine.observe(_carry_side((0.1, 0.0, 0.1)))  # lifted with the hand: held
    assert engine.carrying
    engine.observe(_side(ee=(0.1, 0.0, 0.45), episode="c1"))  # dropped back onto its rest, lifted in this stage
    assert not engine.carrying
    for _ in range(3):
        d = engine.observe(_side(ee=(0.1, 0.0, 0.45), episode="c1"))
    assert not engine.carrying and d.info["stage"] == "approach 0"


def _carry_side(ee, episode="c1"):
    """The box held 3 cm under the TCP; dish_1 instructed, dish_2 a rival destination."""
    ee = np.asarray(ee, float)
    side = _side(ee=ee, box1=ee - [0, 0, 0.03], episode=episode, grip=0.04)
    side["reguide/entities"].append(
        _entity("dish_2", (-0.2, 0.25, 0.006), (0.08, 0.08, 0.006), "fixture", None, cls="dish")
    )
    return side


def _lifted_engine(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    rest = _side(ee=(0.1, 0.0, 0.05), episode="c1", grip=0.04)
    rest["reguide/entities"].append(
        _entity("dish_2", (-0.2, 0.25, 0.006), (0.08, 0.08, 0.006), "fixture", None, cls="dish")
    )
    engine.observe(rest)
    engine.on_chunk(_toward(engine, (0.1, 0.0, 0.05), (0.1, 0.0, 0.05)))
    for z in (0.1, 0.15):  # lifted together with the hand
        d = engine.observe(_carry_side((0.1, 0.0, z)))
        engine.on_chunk(_toward(engine, (0.1, 0.0, z), (0.1, 0.0, z)))
    assert engine.carrying and d.info["stage"] == "carry 0"
    return engine


def _head_for_dish_2(engine, ee, chunks):
    """Feed `chunks` policy chunks that carry the box toward dish_2; where the hand ends up."""
    for _ in range(chunks):
        engine.observe(_carry_side(ee))
        d = engine.on_chunk(_toward(engine, ee, (-0.2, 0.25, 0.15)))
        ee = ee + engine.kappa_p * PROFILE.pos_scale * d.chunk[:5, :3].sum(axis=0)
    return ee


def _masked(stats):
    raw = json.loads(json.dumps(stats.raw))
    raw["classes"]["dish"]["masked"] = True
    return Stats.from_json(raw)


def _carried_to_hand_back(stats):
    """A carry that headed for dish_2, its placement transport run to the hand-back (S5, G8);
    dish_2's class is masked (approached from the side), so the policy places (G11)."""
    engine = _lifted_engine(_masked(stats))
    ee = np.array([0.1, 0.0, 0.15])
    ee = _head_for_dish_2(engine, ee, 3)
    for _ in range(60):
        d = engine.observe(_carry_side(ee))
        if d.query:
            break
        ee = ee + engine.kappa_p * PROFILE.pos_scale * d.chunk[:5, :3].sum(axis=0)
    assert "hand-back" in d.info["cause"]
    return engine, ee


def test_S5_carry_heading_to_another_destination_triggers_a_placement_transport(stats):
    engine = _lifted_engine(stats)
    ee = np.array([0.1, 0.0, 0.15])
    decisions = []
    for _ in range(stats.config.n_consecutive):
        engine.observe(_carry_side(ee))
        d = engine.on_chunk(_toward(engine, ee, (-0.2, 0.25, 0.15)))
        decisions.append(d.info["mode"])
        ee = ee + engine.kappa_p * PROFILE.pos_scale * d.chunk[:5, :3].sum(axis=0)
    assert decisions[:-1] == ["policy"] * (len(decisions) - 1)  # heading counts n consecutive verdicts
    assert decisions[-1] == "transport" and "wrong destination" in d.info["cause"] and "dish_2" in d.info["cause"]
    target = engine.transport.place.object_target
    np.testing.assert_allclose(target[:2], np.array([0.15, 0.2]) + TRUTH.release_offset, atol=2e-3)  # G5


def test_S5_a_movable_destination_competes_as_a_fixture_does(stats):
    """In LIBERO a plate, a bowl or a basket is a movable object of a destination class: a carry
    heading to one that is not instructed is a wrong destination too."""
    def movable(side):
        for e in side["reguide/entities"]:
            if e["name"] == "dish_2":
                e["kind"], e["joint"] = "object", "free"
        return side

    engine = _lifted_engine(stats)
    ee = np.array([0.1, 0.0, 0.15])
    for _ in range(stats.config.n_consecutive):
        engine.observe(movable(_carry_side(ee)))
        d = engine.on_chunk(_toward(engine, ee, (-0.2, 0.25, 0.15)))
        ee = ee + engine.kappa_p * PROFILE.pos_scale * d.chunk[:5, :3].sum(axis=0)
    assert d.info["mode"] == "transport" and "wrong destination" in d.info["cause"] and "dish_2" in d.info["cause"]


def test_S5_carry_heading_to_the_instructed_destination_triggers_nothing(stats):
    # A class reached from the side, so that no completion certificate (G11) watches the carry
    # once it nears the destination: S5 alone is under test.
    engine = _lifted_engine(_masked(stats))
    ee = np.array([0.1, 0.0, 0.15])
    for _ in range(5):
        assert engine.observe(_carry_side(ee)).query
        d = engine.on_chunk(_toward(engine, ee, (0.15, 0.2, 0.15)))
        assert d.info["mode"] == "policy"
        ee = ee + engine.kappa_p * PROFILE.pos_scale * d.chunk[:5, :3].sum(axis=0)


def test_G7_G11_carry_transport_follows_the_profile_and_ends_with_the_escorted_release(stats):
    """A transport onto a supporting surface (an unmasked class) does not hand the release back
    to the policy: on landing one step above the release height it escorts the descent and
    opens at the demonstrated height (G11)."""
    engine = _lifted_engine(stats)
    ee = np.array([0.1, 0.0, 0.15])
    ee = _head_for_dish_2(engine, ee, 3)
    assert engine.transport is not None
    heights, events = [], []
    for _ in range(60):
        d = engine.observe(_carry_side(ee))
        events.append(d.info.get("event", ""))
        if d.query or "release at" in d.info["cause"]:
            break
        for row in d.chunk[:5]:
            step = engine.kappa_p * PROFILE.pos_scale * row[:3]
            assert np.linalg.norm(step) <= engine.s_carry + 1e-9 and row[6] == PROFILE.grip_close
            ee = ee + step
            heights.append(ee[2] - 0.05)  # the box's bottom
    assert not d.query and any("escort to the release height" in e for e in events)
    assert np.all(d.chunk[:, 6] == PROFILE.grip_open) and np.all(d.chunk[:, :6] == 0) and engine.transport is None
    bottom = ee - [0, 0, 0.05]
    place = np.array([0.15, 0.2]) + TRUTH.release_offset
    release = stats.cls("dish").release_height
    assert np.linalg.norm(bottom[:2] - place) <= 0.006 and bottom[2] <= release + engine.eps + 1e-9
    assert max(heights) < 0.2 and min(heights) > -1e-6  # over the table, under the profile's reach


def _until_the_carry_transport(engine, scene):
    """Carry toward dish_2 in `scene(ee)` (a side channel) until S5 starts the placement
    transport; its decision and where the hand is then."""
    ee = np.array([0.1, 0.0, 0.15])
    for _ in range(engine.n):
        engine.observe(scene(ee))
        d = engine.on_chunk(_toward(engine, ee, (-0.2, 0.25, 0.15)))
        if d.info["mode"] == "transport":
            return d, ee
        ee = ee + engine.kappa_p * PROFILE.pos_scale * d.chunk[:5, :3].sum(axis=0)
    raise AssertionError(f"no carry transport: {d.info}")


def test_G11_a_policy_that_hovers_over_the_instructed_destination_itself_gets_the_escort(stats):
    """Found by the habitual diagnostic (D1): the policy carried the object over the instructed
    basket on its own, held it there without descending and never let go; with no transport
    before, no certificate watched it. Dwelling inside Omega_d without descending for longer
    than the Q.95 dwell now starts the escorted release whoever brought it there."""
    engine = _lifted_engine(stats)
    over = np.r_[np.array([0.15, 0.2]) + TRUTH.release_offset, 0.12]  # the box 6 cm over dish_1's target
    limit = stats.cls("dish").dwell_steps
    modes = []
    for _ in range(int(limit // 5) + 3):
        d = engine.observe(_carry_side(over))
        if d.query:
            d = engine.on_chunk(_toward(engine, over, over))  # the policy holds still
        modes.append(d.info["mode"])
        if d.info["mode"] == "transport":
            break
    assert modes[-1] == "transport" and "dwells over its destination" in d.info["cause"]
    assert modes[:-1] == ["policy"] * (len(modes) - 1)


def test_G7_a_carry_transport_goes_over_a_fixture_in_its_way(stats):
    """Found by the habitual diagnostic (A3): backed out of the rack, the bowl was carried on a
    straight line into the rack's open front and against its side wall. Where the path to the
    instructed destination crosses a fixture, the object now rises over it first."""
    engine = _lifted_engine(stats)
    wall_c, wall_h = np.array([0.15, 0.15, 0.2]), np.array([0.1, 0.01, 0.2])  # between the box and dish_1 (0.15, 0.2)

    def with_wall(ee):
        side = _carry_side(ee)
        side["reguide/entities"].append(_entity("rack_1", wall_c, wall_h, "fixture", None, cls="shelf"))
        return side

    d, ee = _until_the_carry_transport(engine, with_wall)
    first = engine.kappa_p * PROFILE.pos_scale * d.chunk[:, :3]
    assert np.allclose(first[:, :2], 0.0) and np.all(first[:, 2] > 0)  # straight up first
    box_half = np.array([0.04, 0.02])
    for _ in range(60):
        for row in d.chunk[:5]:
            ee = ee + engine.kappa_p * PROFILE.pos_scale * row[:3]
            box = ee - [0, 0, 0.03]
            if np.all(np.abs(box[:2] - wall_c[:2]) < wall_h[:2] + box_half):  # over the wall's footprint
                assert box[2] - 0.02 >= wall_c[2] + wall_h[2]  # ... above its top
        d = engine.observe(with_wall(ee))
        if d.query or "escort" in d.info["cause"]:
            break
    assert "escort" in d.info["cause"] and ee[1] > 0.17  # it got there, past the wall


@pytest.mark.parametrize("yaw_free", [True, False])
def test_G3_the_posture_target_is_the_nearer_half_turn_of_the_demonstrated_one(yaw_free):
    """Found by the habitual diagnostic (B4): the demonstrated grasp rotation of the bowl is a
    half turn about the tool axis from the hand's, an equivalent posture for the jaws; the
    transport turned the hand half round toward it and handed back mid-turn, the closing axis
    no longer across the rim it had been aimed at. R* is now the nearer of the two."""
    from proxy.guidance import rot as R
    from proxy.side_channel import Entity

    bowl = Entity(
        "bowl_1",
        "object",
        np.array([0.0, 0.0, 0.03]),
        np.array([1.0, 0, 0, 0]),
        np.array([0.055, 0.055, 0.03]),
        "free",
        None,
        None,
    )
    type_stats = TypeStats(0, (0.055, 0.055, 0.03), True, None, 0.1)
    slice_ = SliceStats("type", "bowl", 0, (0.0, 0.055, -0.015), (0.0, 0.0, 0.0, 1.0), None, yaw_free, None)
    hand = R.rz(0.3)
    t = tgt.approach_target(bowl, type_stats, slice_, np.array([0.0, 0.05, 0.25]), hand, 0.05, 0.004)
    assert R.angle(t.rot.T @ hand) == pytest.approx(R.gripper_angle(t.rot, hand))  # the nearer half turn
    if yaw_free:  # the frame follows the hand's yaw, and the demonstrated turn is the jaws' half turn
        assert R.angle(t.rot.T @ hand) == pytest.approx(0.0, abs=1e-7)


@pytest.mark.parametrize("hand_yaw", [0.3, 0.7, 1.0, -2.0])
def test_G1_the_target_squares_the_hand_to_a_face_of_a_square_box(hand_yaw):
    """A square box is seen modulo a quarter turn: R* is square to the face nearest the hand's
    heading, however the hand is turned, so the open jaws straddle two faces and never its
    diagonal (the D4 carton). A round object's target keeps the hand's own heading."""
    from proxy.guidance import rot as R
    from proxy.side_channel import Entity

    yaw = 0.2
    carton = Entity("milk_1", "object", np.array([0.1, 0.0, 0.09]), np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]),
                    np.array([0.04, 0.04, 0.09]), "free", None, None)
    box = TypeStats(0, (0.035, 0.035, 0.09), False, None, 0.05, Shape(0.18, (0.07, 0.07), 1.0))
    slice_ = SliceStats("type", "carton", 0, (0.0, 0.0, -0.03), (1.0, 0.0, 0.0, 0.0), None, False, None)
    hand = R.rz(hand_yaw)
    t = tgt.approach_target(carton, box, slice_, np.array([0.1, 0.0, 0.3]), hand, 0.05, 0.004)
    off_face = (R.yaw(t.rot) - yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4
    assert off_face == pytest.approx(0.0, abs=1e-7)
    assert abs((R.yaw(t.rot) - hand_yaw + np.pi / 2) % np.pi - np.pi / 2) <= np.pi / 4 + 1e-9  # the nearest face
    can = TypeStats(0, (0.033, 0.033, 0.05), True, None, 0.05, Shape(0.1, (0.066, 0.066), 0.84))
    free = SliceStats("type", "can", 0, (0.0, 0.0, -0.03), (1.0, 0.0, 0.0, 0.0), None, True, None)
    round_ = tgt.approach_target(carton, can, free, np.array([0.1, 0.0, 0.3]), hand, 0.05, 0.004)
    assert tgt.yaw_residual(round_, hand) == 0.0 and R.angle(round_.rot.T @ hand) == pytest.approx(0.0, abs=1e-7)


@pytest.mark.parametrize("stands", [0.05, np.pi + 0.05])
def test_G1_a_box_whose_yaw_is_known_up_to_a_half_turn_takes_the_frame_that_puts_the_posture_nearer_the_hand(stands):
    """LIBERO's chocolate pudding (8 x 4.6 cm) stands at 180 degrees; the derived side channel
    registers its footprint at 5, as a silhouette shows it, and says so (`half_turn`). The
    demonstrated grasp leans: through the frame turned half round, R* leans the other way, 13
    degrees from a hand that approaches as demonstrated (the scripted hand in B2 was 13 degrees
    from the true R* and 19.5 from the turned one, and its chunk took it past the slice's 21.5
    degrees: S6, a transport the oracle side channel never gave). With `half_turn` the frame is
    the one that puts R* nearer the hand, whichever way the box was registered; without it, the
    side channel's yaw decides."""
    from proxy.guidance import rot as R
    from proxy.side_channel import Entity

    lean = (0.04099, -0.105901, 0.992767, -0.038973)   # (w, x, y, z): the pudding's mined grasp rotation
    box = TypeStats(8, (0.0401, 0.02316, 0.01371), False, None, 0.1, Shape(0.0274, (0.0802, 0.0463), 1.0))
    slice_ = SliceStats("task", "chocolate_pudding", 8, (0.0017, 0.0006, -0.0055), lean, 0.376, False, 0.003)
    hand = R.rz(np.pi + 0.05) @ R.from_quat(lean)   # approaching as demonstrated, the box at 180 degrees

    def target(yaw, half_turn):
        pudding = Entity("pudding", "object", np.array([-0.07, 0.08, 0.45]),
                         np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]), np.array([0.04, 0.023, 0.0137]), "free",
                         half_turn=half_turn)
        return tgt.approach_target(pudding, box, slice_, np.array([-0.07, 0.08, 0.6]), hand, 0.01, 0.004)

    assert tgt.posture_error(target(stands, True), hand) == pytest.approx(0.0, abs=1e-6)
    told = tgt.posture_error(target(stands, False), hand)
    if stands < np.pi:   # registered the other way round, and taken at its word
        assert np.degrees(told) == pytest.approx(13.0, abs=0.5)
    else:
        assert told == pytest.approx(0.0, abs=1e-6)


def test_G6_a_carry_transport_leaves_the_fixture_it_starts_in_the_shortest_way(stats):
    """Found by the habitual diagnostic (A3): a bowl held in the open front of a wine rack and
    sent to a drawer beside it was carried sideways through the rack's wall and knocked out of
    the hand. The placement transport now first backs the object out of the fixture it is in,
    along the axis of least penetration (here -y), and only then heads for its destination."""
    engine = _lifted_engine(stats)

    def in_shelf(ee):
        side = _carry_side(ee)
        box = ee - [0, 0, 0.03]  # its +y face 2 cm into the shelf's open front
        side["reguide/entities"].append(
            _entity("shelf_1", (box[0], box[1] + 0.11, 0.2), (0.15, 0.12, 0.2), "fixture", None, cls="shelf")
        )
        return side

    d, _ = _until_the_carry_transport(engine, in_shelf)
    assert "out of shelf_1 first" in d.info.get("event", "")
    move = engine.kappa_p * PROFILE.pos_scale * d.chunk[:, :3].sum(axis=0)
    assert move[1] == pytest.approx(-0.03 - 0.02, abs=1e-6) and abs(move[0]) < 1e-9 and abs(move[2]) < 1e-9
    assert np.all(d.chunk[:, 6] == PROFILE.grip_close)


def test_G8_carry_transport_hands_back_where_the_class_is_masked(stats):
    """A class approached from the side (masked, G7) keeps the policy's placement: the carry
    transport hands back one step above the release height."""
    engine, _ = _carried_to_hand_back(stats)
    assert engine.transport is None and engine.landed_place is not None


def test_S1_the_first_frame_retrieves_the_habitual_destinations(stats):
    from stats import embedding

    red, blue = np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64, 3), np.uint8)
    red[..., 0], blue[..., 2] = 200, 200
    raw = json.loads(json.dumps(stats.raw))
    clause = {
        "object": "box_2",
        "object_type": "box",
        "destination": "dish_2",
        "region": None,
        "class": "dish",
        "relation": "on",
    }
    raw["scenes"] = {
        "red_room": {"embedding": embedding.embed(red).tolist(), "tasks": [{"task": "t", "clauses": [clause]}]},
        "blue_room": {"embedding": embedding.embed(blue).tolist(), "tasks": []},
    }
    engine = GuidanceEngine(Stats.from_json(raw), GuidanceConfig(profile=PROFILE))
    side = _carry_side((0.1, 0.0, 0.1))
    engine.observe(side)
    assert engine.set_first_frame(blue) == "blue_room"
    assert not engine.habits.habitual(engine.grounding.entities["dish_2"], engine.grounding)
    engine.observe(side | {"reguide/episode": "the next one"})  # S1 retrieves once an episode
    assert engine.set_first_frame(red) == "red_room"
    assert engine.habits.habitual(engine.grounding.entities["dish_2"], engine.grounding)


def _ablated(stats, spec):
    from proxy.guidance.ablations import Ablations

    return GuidanceEngine(stats, GuidanceConfig(profile=PROFILE, ablations=Ablations.parse(spec)))


def test_A1_naive_transport_goes_over_the_object_at_the_start(stats):
    engine = _ablated(stats, "A1")
    side = _side() | {"reguide/ee_quat": DEMO_POSTURE}
    engine.observe(side)
    d = engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (0.1, 0.0, 0.06)))  # even heading the right way
    assert d.info["mode"] == "transport" and "A1" in d.info["cause"]
    np.testing.assert_allclose(engine.transport.target.pos, [0.1, 0.0, 0.04 + 0.25])


def test_A2_without_competing_referents_a_habitual_commitment_goes_unseen(stats):
    engine = _ablated(stats, "no-competing-referents")
    side = _side() | {"reguide/ee_quat": DEMO_POSTURE}
    engine.observe(side)
    d = engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06)))
    assert d.info["mode"] == "policy" and d.info["referent"] == ""


def test_A4_without_precontact_sets_the_target_is_a_fixed_hover(stats):
    engine = _ablated(stats, "A4")
    side = _side()
    engine.observe(side)
    engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06)))
    np.testing.assert_allclose(engine.transport.target.pos, [0.1, 0.0, 0.29])


def test_A5_without_bounded_transport_steps_exceed_the_demonstrated_bound(stats):
    full, ablated = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE)), _ablated(stats, "A5")
    steps = []
    for engine in (full, ablated):
        side = _side()
        engine.observe(side)
        d = engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06)))
        steps.append(np.linalg.norm(d.chunk[0, :3]) * engine.kappa_p * PROFILE.pos_scale)
    assert steps[0] <= full.s + 1e-9 < steps[1]


def test_ablations_are_named_or_refused():
    from proxy.guidance.ablations import Ablations

    assert Ablations.parse("A3,no-hand-back-assistance").ids == {"A3", "A6"}
    with pytest.raises(ValueError, match="unknown ablation 'A9'"):
        Ablations.parse("A9")


def test_G11_escort_descends_and_releases_when_the_object_dwells_over_its_destination(stats):
    engine, ee = _carried_to_hand_back(stats)
    ee = ee + [0, 0, 0.03]  # the policy lifts a little and then hovers there, never letting go
    hover = np.zeros((10, 7))
    hover[:, 6] = PROFILE.grip_close
    dwell = stats.cls("dish").dwell_steps
    for _ in range(int(dwell // 5) + 3):
        d = engine.observe(_carry_side(ee))
        if not d.query:
            break
        engine.on_chunk(hover)
    assert d.info["mode"] == "transport" and "escort" in d.info["cause"]
    for _ in range(20):  # the escort comes down, then opens
        for row in d.chunk[:5]:
            ee = ee + engine.kappa_p * PROFILE.pos_scale * row[:3]
        d = engine.observe(_carry_side(ee))
        if "release" in d.info["cause"]:
            break
    assert "escort released" in d.info["event"] and np.all(d.chunk[:, 6] == PROFILE.grip_open)
    assert np.all(d.chunk[:, :6] == 0)
    assert ee[2] - 0.05 <= stats.cls("dish").release_height + engine.eps + 1e-6


def test_G9_while_carrying_the_policy_cannot_drag_the_object_under_the_floor(stats):
    engine = _lifted_engine(stats)
    ee = np.array([0.1, 0.0, 0.15])
    engine.observe(_carry_side(ee))
    down = _toward(engine, ee, (0.1, 0.05, 0.05))  # straight down, far from the dish
    out = engine.on_chunk(down)
    assert out.info["mode"] == "policy"
    bottom = 0.1  # the box's bottom over the table, 5 cm under the TCP
    floor = max(stats.cls("dish").profile.lower[:5])
    for row in out.chunk:
        bottom += engine.kappa_p * PROFILE.pos_scale * row[2]
        assert bottom >= min(floor, 0.1) - 1e-6
    full_drop = 0.1 + engine.kappa_p * PROFILE.pos_scale * down[:, 2].sum()
    assert full_drop < floor  # the raw chunk would have gone under it


coord = st.floats(-0.3, 0.3, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(coord, coord, st.floats(0.0, 0.2), st.floats(0.01, 0.1), st.floats(0.0, 0.1)), min_size=1, max_size=6
    ),
    st.tuples(coord, coord, st.floats(0.0, 0.4)),
    st.tuples(coord, coord, st.floats(0.0, 0.4)),
)
def test_S3_the_policy_referent_is_the_nearest_committed_box(boxes, now, hat):
    """The vectorised referent agrees with Eq. 3 applied box by box."""
    bs = [Box(f"b{i}", np.array([x, y, z]), np.full(3, h), rho) for i, (x, y, z, h, rho) in enumerate(boxes)]
    now, hat = np.array(now), np.array(hat)
    ref = policy_referent(bs, now, hat, 0.004)
    ok = [b for b in bs if committed(b, now, hat, 0.004)]
    if not ok:
        assert ref is None
    else:
        dist = {b.name: np.linalg.norm(np.maximum(np.abs(hat - b.centre) - b.half, 0)) for b in ok}
        assert ref in dist and dist[ref] == pytest.approx(min(dist.values()))


def test_P4_committing_to_another_clauses_object_switches_the_instance(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side = _side() | {"reguide/ee_quat": DEMO_POSTURE}
    side["reguide/entities"].append(
        _entity("dish_2", (-0.2, 0.25, 0.006), (0.08, 0.08, 0.006), "fixture", None, cls="dish")
    )
    side["reguide/task"] = {
        "clauses": [{"object": "box_1", "destination": "dish_1"}, {"object": "box_2", "destination": "dish_2"}]
    }
    engine.observe(side)
    d = engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06)))  # towards box_2: clause 1's
    assert d.info["mode"] == "policy" and "instance switch" in d.info["cause"] and engine.stage == 1
    assert d.info["transports_left"] == stats.config.transports_per_stage


def test_P4_no_transport_starts_while_the_next_clause_arms(stats):
    """After a placement the next clause arms once the hand has left the placed object; until
    then the policy's chunk is not judged (it still points at the completed placement)."""
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))

    def scene(ee, box1, grip):
        side = _side(ee=ee, box1=box1, episode="two", grip=grip)
        side["reguide/entities"].append(
            _entity("dish_2", (-0.2, 0.25, 0.006), (0.08, 0.08, 0.006), "fixture", None, cls="dish"))
        side["reguide/task"] = {"clauses": [{"object": "box_1", "destination": "dish_1", "relation": "on"},
                                            {"object": "box_2", "destination": "dish_2", "relation": "on"}]}
        return side

    engine.observe(scene((0.1, 0.0, 0.05), (0.1, 0.0, 0.02), 0.04))
    engine.on_chunk(_toward(engine, (0.1, 0.0, 0.05), (0.1, 0.0, 0.05)))
    for ee in ((0.1, 0.0, 0.1), (0.1, 0.0, 0.15), (0.15, 0.2, 0.15)):  # lifted, carried over dish_1
        assert engine.observe(scene(ee, np.asarray(ee) - [0, 0, 0.03], 0.04)).query
        engine.on_chunk(_toward(engine, ee, ee))
    assert engine.carrying
    placed, hand = (0.15, 0.2, 0.032), (0.2, 0.2, 0.062)   # set down on dish_1; the hand, open, still beside it
    d = engine.observe(scene(hand, placed, 0.08))
    assert engine.phase is Phase.ARMING and engine.stage == 1 and d.query, d.info
    d = engine.on_chunk(_toward(engine, hand, (0.15, 0.2, 0.05)))   # back down to dish_1, not to box_2
    assert d.info["mode"] == "policy" and engine.transport is None and engine.phase is Phase.ARMING


def test_G11_a_release_outside_the_destination_certifies_a_second_transport(stats):
    engine = _lifted_engine(stats)
    _head_for_dish_2(engine, np.array([0.1, 0.0, 0.15]), 3)  # one transport spent in this stage
    assert engine.transport is not None and engine.budget == 1
    away = _carry_side((0.0, -0.1, 0.2))
    away["reguide/entities"][0]["pos"] = np.array([0.0, -0.1, 0.02])  # it fell, away from any dish
    d = engine.observe(away)
    assert not engine.carrying and engine.certified and "released outside" in d.info["event"]
    assert engine.may_start


def test_G11_dwelling_beside_the_acceptance_region_transports_again(stats):
    engine, ee = _carried_to_hand_back(stats)
    ee = ee + [0.075, 0.0, 0.03]  # the policy slides it to the dish's rim, outside Omega_d, and stays
    hover = np.zeros((10, 7))
    hover[:, 6] = PROFILE.grip_close
    for _ in range(int(stats.cls("dish").dwell_steps // 5) + 3):
        d = engine.observe(_carry_side(ee))
        if not d.query:
            break
        engine.on_chunk(hover)
    assert d.info["mode"] == "transport" and "dwells outside" in d.info["cause"] and engine.budget == 0


def test_G10_a_regrasp_does_not_refill_the_stage_budget(stats):
    engine = _lifted_engine(stats)
    approach_left = engine.budgets[(0, False)]
    _head_for_dish_2(engine, np.array([0.1, 0.0, 0.15]), 3)  # one carry transport spent
    assert engine.transport is not None and engine.budget == 1
    dropped = _carry_side((0.0, -0.1, 0.2))
    dropped["reguide/entities"][0]["pos"] = np.array([0.0, -0.1, 0.02])
    engine.observe(dropped)
    assert not engine.carrying and engine.budget == approach_left  # back to the approach's own budget
    for z in (0.05, 0.1, 0.15):  # grasped and lifted again
        engine.observe(_carry_side((0.0, -0.1, z)))
    assert engine.carrying and engine.budget == 1
