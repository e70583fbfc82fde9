"""The xArm6's published kinematics, the twin built from them, and the safety layer below the
wrapper (#14)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_client import safety, twin, xarm6


def _random_q(rng, limits):
    lo, hi = np.array(limits).T
    return rng.uniform(np.maximum(lo, -math.pi), np.minimum(hi, math.pi))


def test_the_urdf_joint_origins_and_the_dh_table_give_one_arm():
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = _random_q(rng, xarm6.URDF_LIMITS)
        assert np.abs(xarm6.fk_urdf(q) - xarm6.fk_dh(q)).max() < 1e-9
    # UFACTORY's zero pose: the flange at (0.207, 0, 0.112) m, pointing down.
    zero = xarm6.fk_urdf(np.zeros(6))
    assert np.allclose(zero[:3, 3], [0.207, 0.0, 0.112], atol=1e-12)
    assert np.allclose(zero[:3, 2], [0, 0, -1], atol=1e-12)


def test_the_twin_is_the_published_arm_to_1e_9():
    import mujoco

    arm = twin.TwinArm(realtime=False, do_not_open=True)
    rng = np.random.default_rng(1)
    for _ in range(100):
        q = _random_q(rng, arm.limits)
        arm.data.qpos[arm._q_adr] = q
        mujoco.mj_kinematics(arm.model, arm.data)
        assert np.abs(arm.flange() - xarm6.fk_urdf(q)).max() < 1e-9
        assert np.abs(arm.data.site_xpos[arm._tcp] - xarm6.tcp(xarm6.fk_dh(q))[:3, 3]).max() < 1e-9


def test_the_joint_limits_are_the_sdks_for_the_model_number():
    from xarm.core.config.x_config import XCONF

    table = XCONF.Robot.JOINT_LIMITS[XCONF.Robot.Axis.XARM6]
    assert xarm6.joint_limits(6) == tuple(tuple(r) for r in table[6])
    assert xarm6.joint_limits(12) == tuple(tuple(r) for r in table[12])
    # A serial number from 1305 on takes the 61305 row, as the SDK decides.
    assert xarm6.joint_limits(6, serial="XI1306000000") == tuple(tuple(r) for r in table[61305])
    with pytest.raises(ValueError, match="model number 99"):
        xarm6.joint_limits(99)


LAYER = safety.SafetyLayer()


@st.composite
def _state_and_target(draw):
    unit = draw(st.lists(st.floats(0, 1), min_size=6, max_size=6))
    q_now = LAYER.lo + np.array(unit) * (LAYER.hi - LAYER.lo)
    target = draw(st.lists(st.floats(-20, 20, allow_nan=False), min_size=6, max_size=6))
    near = draw(st.booleans())   # half the targets a small step away, where the floor decides
    if near:
        target = q_now + np.array(target) * 0.02
    return q_now, np.array(target)


@settings(max_examples=400, deadline=None)
@given(_state_and_target())
def test_no_command_over_a_limit_gets_through(case):
    q_now, target = case
    v = LAYER.check(q_now, target)
    assert np.all(v.q >= LAYER.lo - 1e-12) and np.all(v.q <= LAYER.hi + 1e-12)
    assert np.max(np.abs(v.q - q_now)) <= LAYER.step_bound + 1e-9
    assert LAYER.step_bound == pytest.approx(0.2)   # 2.0 rad/s at 10 Hz binds before 0.30 rad
    low = LAYER.lowest(v.q)
    assert low >= LAYER.table_z + LAYER.floor or low >= LAYER.lowest(q_now) - 1e-12


def test_a_refused_or_clipped_command_is_counted():
    layer = safety.SafetyLayer()
    home = np.array(xarm6.HOME)
    assert layer.check(home, home + 0.05).clipped == ()
    v = layer.check(home, home + [1.0, 0, 0, 0, 0, 0])
    assert v.clipped == ("joint speed",) and v.q[0] == pytest.approx(home[0] + 0.2)
    # Straight down into the table: joint 2 forward lowers the tool.
    down = home.copy()
    for _ in range(30):
        v = layer.check(down, down + [0, 0.2, 0, 0, 0, 0])
        if v.refused:
            break
        down = v.q
    assert v.refused == "floor" and np.array_equal(v.q, down)
    assert layer.counts["floor"] == 1 and layer.counts["joint speed"] == 1


@pytest.mark.parametrize("bad", [[float("nan")] * 6, [0.0] * 5, "home", [0, 0, 0, float("inf"), 0, 0]])
def test_a_malformed_or_nan_target_stops_the_arm(bad):
    with pytest.raises(safety.SafetyStop):
        LAYER.check(np.array(xarm6.HOME), bad)


def test_the_twins_controller_raises_the_real_backstops_errors():
    arm = twin.TwinArm(realtime=False)
    for call, kwargs in LAYER.backstops().items():
        assert getattr(arm, call)(**kwargs) == 0
    arm.motion_enable(True)
    arm.set_mode(6)
    assert arm.set_state(0) == 0
    far = list(np.array(arm.limits)[:, 1])   # the SDK's limit itself is outside the reduced range
    assert arm.set_servo_angle(angle=far, speed=1.0, wait=False) == 1
    assert arm.get_err_warn_code()[1][0] == 23
    assert arm.set_servo_angle(angle=list(xarm6.HOME), speed=1.0) == 1   # stopped until cleared
    arm.clean_error()
    arm.motion_enable(True)
    arm.set_mode(6)
    assert arm.set_state(0) == 0
    assert arm.set_servo_angle(angle=list(xarm6.HOME), speed=3.0) == 1 and arm.error_code == 24
    arm.disconnect()
