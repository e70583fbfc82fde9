"""Action profiles (P1, the guidance-core issue, item 4): the engine reads and writes a
backbone's own action layout through its profile. The joint profile runs on the benchmark's
small six-joint arm (`proxy.guidance_bench.ARM`), the abs-eef profile on absolute TCP poses;
both are driven through the engine's public API as a robot would execute them."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from proxy.config import ProxyConfig
from proxy.errors import ConfigError
from proxy.guidance import GuidanceConfig, GuidanceEngine, make
from proxy.guidance import target as tgt
from proxy.guidance.kinematics import Chain
from proxy.guidance.profiles import AbsEef, Joint
from proxy.guidance_bench import START, arm_xml
from proxy.side_channel import SideChannel
from tests.test_guidance import TRUTH, _side, stats  # noqa: F401  (the statistics fixture)

parse = SideChannel.from_wire


@pytest.fixture(scope="module")
def joint() -> Joint:
    return Joint(Chain(mujoco.MjModel.from_xml_string(arm_xml()), "tcp"))


def _wxyz(rot: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(rot).as_quat()
    return np.r_[q[3], q[:3]]


def _arm_side(joint: Joint, q: np.ndarray, **kw) -> dict:
    """The test scene with the hand where the arm's joints `q` put it."""
    pos, rot = joint.chain.fk(q)
    return _side(**kw) | {"reguide/ee_pos": pos, "reguide/ee_quat": _wxyz(rot), "reguide/joints": np.array(q)}


def _rows_toward(start: np.ndarray, goal, rows=10, step=0.03) -> np.ndarray:
    """Core-layout rows (metres) from `start` toward `goal`, at most `step` a row, gripper open (0)."""
    out = np.zeros((rows, 7))
    pos = np.array(start, float)
    for k in range(rows):
        d = np.asarray(goal, float) - pos
        n = np.linalg.norm(d)
        out[k, :3] = d if n <= step else d / n * step
        pos = pos + out[k, :3]
    return out


def test_P1_abs_eef_rows_round_trip_through_the_core_layout():
    rng = np.random.default_rng(0)
    profile = AbsEef()
    g = parse(_side() | {"reguide/ee_quat": _wxyz(Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix())})
    chunk = np.c_[rng.uniform(-0.3, 0.3, (10, 3)), Rotation.random(10, random_state=1).as_rotvec(),
                  rng.uniform(0, 1, 10)]
    back = profile.from_delta(profile.to_delta(chunk, g), g)
    np.testing.assert_allclose(back[:, :3], chunk[:, :3], atol=1e-9)
    np.testing.assert_allclose(Rotation.from_rotvec(back[:, 3:6]).as_matrix(),
                               Rotation.from_rotvec(chunk[:, 3:6]).as_matrix(), atol=1e-9)
    np.testing.assert_array_equal(back[:, 6], chunk[:, 6])
    pos, rot = profile.endpoint(chunk, g, g.ee_pos)  # S2 with unit gains: the last row's pose
    np.testing.assert_allclose(pos, chunk[-1, :3], atol=1e-12)
    np.testing.assert_allclose(rot, Rotation.from_rotvec(chunk[-1, 3:6]).as_matrix(), atol=1e-12)


def test_P1_joint_rows_round_trip_through_the_core_layout(joint):
    side = _arm_side(joint, START)
    g = parse(side)
    rows = _rows_toward(g.ee_pos, (0.1, 0.05, 0.12))
    rows[:, 3:6] = [0.0, 0.0, 0.04]  # and a turn about the vertical
    chunk = joint.from_delta(rows, g)
    assert chunk.shape == (10, 7)
    again = joint.to_delta(chunk, g)
    np.testing.assert_allclose(again[:, :3], rows[:, :3], atol=1e-3)   # the IK's tolerances
    np.testing.assert_allclose(again[:, 3:6], rows[:, 3:6], atol=1e-2)
    pos, rot = joint.endpoint(chunk, g, g.ee_pos)
    want_pos, want_rot = joint.chain.fk(chunk[-1, :6])
    np.testing.assert_allclose(pos, want_pos + (g.ee_pos - joint.chain.fk(START)[0]), atol=1e-12)
    np.testing.assert_allclose(rot, want_rot, atol=1e-12)
    assert np.all(np.abs(np.diff(np.r_[[START], chunk[:, :6]], axis=0)) < 0.3)  # continuous from the state


def _run_joint_transport(engine, joint, q, limit=40, replan=5):
    """Execute joint targets as the arm would (row `replan` reached), until the engine hands back."""
    for _ in range(limit):
        side = _arm_side(joint, q)
        before = joint.chain.fk(q)[0]
        d = engine.observe(side)
        if d.query:
            return d, side
        assert d.info["mode"] == "transport"
        assert joint.chain.within_limits(d.chunk[:, :6].max(0)) and joint.chain.within_limits(d.chunk[:, :6].min(0))
        for row in d.chunk[:replan]:  # G6: every row is a bounded step
            here = joint.chain.fk(row[:6])[0]
            assert np.linalg.norm(here - before) <= engine.s + 1e-3
            before = here
        q = d.chunk[replan - 1, :6]
    raise AssertionError("the transport never handed back")


def test_S4_G6_G8_with_joint_targets_a_wrong_binding_is_carried_to_the_precontact_set(stats, joint):  # noqa: F811
    engine = GuidanceEngine(stats, GuidanceConfig(profile=joint))
    side = _arm_side(joint, START)
    assert engine.observe(side).query
    g = parse(side)
    policy = joint.from_delta(_rows_toward(g.ee_pos, (-0.15, 0.0, 0.06)), g)  # toward the habitual box_2
    d = engine.on_chunk(policy)
    assert d.info["mode"] == "transport" and "wrong binding" in d.info["cause"]
    assert d.chunk.shape == (10, 7) and np.all(d.chunk[:, 6] == joint.grip_open)
    target = engine.transport.target
    d, side = _run_joint_transport(engine, joint, d.chunk[4, :6])
    assert "hand-back" in d.info["cause"]
    g = parse(side)
    assert tgt.in_precontact(target, g.ee_pos, g.ee_rot)


def test_G12_the_envelope_holds_joint_targets_to_the_demonstrated_step(stats, joint):  # noqa: F811
    engine = GuidanceEngine(stats, GuidanceConfig(profile=joint))
    turned = joint.chain.ik(joint.chain.fk(START)[0], Rotation.from_rotvec([0, 0, TRUTH.grasp_yaw]).as_matrix(), START)
    assert turned.ok  # already turned as the demonstrations are (no posture mismatch, S6)
    side = _arm_side(joint, turned.q)
    engine.observe(side)
    g = parse(side)
    policy = joint.from_delta(_rows_toward(g.ee_pos, (0.1, 0.0, 0.10), step=0.02), g)  # the instructed box_1
    fast = joint.from_delta(_rows_toward(g.ee_pos, (0.1, 0.0, 0.10), step=0.06), g)
    d = engine.on_chunk(fast)
    bound = stats.globals.envelope_approach * stats.globals.kappa_p * stats.config.pos_scale
    assert d.info["mode"] == "policy" and bound < 0.06
    first = joint.chain.fk(d.chunk[0, :6])[0]
    assert np.linalg.norm(first - g.ee_pos) == pytest.approx(bound, abs=1e-3)
    engine2 = GuidanceEngine(stats, GuidanceConfig(profile=joint))
    engine2.observe(side)
    slow = engine2.on_chunk(policy)
    if np.linalg.norm(joint.chain.fk(policy[0, :6])[0] - g.ee_pos) < bound:  # within it: the policy's own targets
        np.testing.assert_array_equal(slow.chunk, policy.astype(slow.chunk.dtype))


def test_the_joint_profile_without_joint_state_passes_through_and_says_so(stats, joint):  # noqa: F811
    engine = GuidanceEngine(stats, GuidanceConfig(profile=joint))
    side = _arm_side(joint, START)
    del side["reguide/joints"]
    engine.observe(side)
    chunk = np.tile(np.r_[START, 0.0], (10, 1))
    d = engine.on_chunk(chunk)
    assert d.info["mode"] == "passthrough" and "reguide/joints" in d.info["cause"]
    np.testing.assert_array_equal(d.chunk, chunk)


def test_an_unreachable_transport_dissolves_and_says_so(stats, joint):  # noqa: F811
    """The instructed box_1 lies 1.5 m out, past the arm's reach: the transport S4 starts
    carries the arm to the edge of its reach, where the next rows have no joint solution; the
    transport dissolves, the decision says why, and the policy is queried again."""
    engine = GuidanceEngine(stats, GuidanceConfig(profile=joint))
    side = _arm_side(joint, START, box1=(1.5, 0.0, 0.02))
    engine.observe(side)
    g = parse(side)
    d = engine.on_chunk(joint.from_delta(_rows_toward(g.ee_pos, (-0.15, 0.0, 0.06)), g))
    assert d.info["mode"] == "transport"
    for _ in range(200):
        if d.info["mode"] != "transport":
            break
        d = engine.observe(_arm_side(joint, d.chunk[4, :6].astype(float), box1=(1.5, 0.0, 0.02)))
    assert d.info["mode"] == "passthrough" and "no joint solution" in d.info["cause"], d.info
    assert d.query and engine.transport is None and "transport dissolved" in d.info["event"]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=st.lists(st.floats(-1.5, 1.5), min_size=6, max_size=6),
       chunk=st.lists(st.lists(st.floats(-6.0, 6.0), min_size=7, max_size=7), min_size=10, max_size=10),
       box=st.tuples(st.floats(-0.4, 0.4), st.floats(-0.4, 0.4)))
def test_the_joint_profile_never_emits_a_target_outside_the_joint_limits(stats, joint, q, chunk, box):  # noqa: F811
    """Whatever the state and whatever the policy sends (its own targets out of range included),
    for several replans: every chunk the engine sends lies within the joint limits."""
    engine = GuidanceEngine(stats, GuidanceConfig(profile=joint))
    q = np.clip(np.asarray(q), joint.chain.lower, joint.chain.upper)
    chunk = np.asarray(chunk)
    for _ in range(4):
        d = engine.observe(_arm_side(joint, q, box1=(box[0], box[1], 0.02)))
        if d.query:
            d = engine.on_chunk(chunk)
        assert np.all(d.chunk[:, :6] >= joint.chain.lower) and np.all(d.chunk[:, :6] <= joint.chain.upper)
        q = d.chunk[4, :6].astype(float)


def test_the_proxy_names_a_missing_robot_model(tmp_path):
    with pytest.raises(ConfigError, match="--robot-model"):
        ProxyConfig(upstreams=("ws://localhost:1",), profile="joint")
    with pytest.raises(ConfigError, match="--robot-model"):
        ProxyConfig(upstreams=("ws://localhost:1",), robot_model="arm.xml")
    with pytest.raises(ValueError, match="no such file"):
        make("joint", tmp_path / "none.xml")
    (tmp_path / "arm.xml").write_text(arm_xml())
    assert make("joint", tmp_path / "arm.xml").dim == 7
    with pytest.raises(ValueError, match="unknown; profiles: delta-eef, abs-eef, joint"):
        make("joint-space")
