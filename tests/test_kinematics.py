"""Kinematics for a joint-space profile (the guidance-core issue, item 4): forward kinematics of
an MJCF arm against an independent product of its joint transforms, inverse kinematics that
round-trips reachable poses and never leaves the joint limits. The arm is the small six-joint
one of the guidance benchmark (`proxy.guidance_bench.ARM`), after a free-floating object so
that its joints do not start the model's coordinates."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from proxy.guidance.kinematics import Chain
from proxy.guidance_bench import ARM, ARM_BASE, ARM_TOOL, arm_xml

BOX = '<body name="box" pos="0.5 0 0.1"><freejoint/><geom type="box" size="0.02 0.02 0.02"/></body>'


def _xml() -> str:
    return arm_xml(before=BOX)


@pytest.fixture(scope="module")
def chain(tmp_path_factory) -> Chain:
    path = tmp_path_factory.mktemp("arm") / "arm6.xml"
    path.write_text(_xml())
    return Chain(path, "tcp")


def _product(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FK by hand: the base's offset, then per link its offset and its turn about its axis."""
    pos, rot = np.array(ARM_BASE), np.eye(3)
    for (offset, axis, _), angle in zip(ARM, q):
        pos = pos + rot @ np.asarray(offset, float)
        rot = rot @ Rotation.from_rotvec(np.asarray(axis, float) * angle).as_matrix()
    return pos + rot @ np.asarray(ARM_TOOL), rot


def _random(chain: Chain, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(np.maximum(chain.lower, -3.0), np.minimum(chain.upper, 3.0))


def test_the_chain_is_the_arms_six_hinges_after_the_free_object(chain):
    assert chain.joints == [f"j{k}" for k in range(6)] and list(chain.qadr) == list(range(7, 13))


def test_forward_kinematics_is_the_product_of_the_joint_transforms(chain):
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = _random(chain, rng)
        pos, rot = chain.fk(q)
        want_pos, want_rot = _product(q)
        np.testing.assert_allclose(pos, want_pos, atol=1e-9)
        np.testing.assert_allclose(rot, want_rot, atol=1e-9)


def test_inverse_kinematics_round_trips_reachable_poses(chain):
    rng = np.random.default_rng(1)
    reached = 0
    for _ in range(40):
        q_true = _random(chain, rng)
        pos, rot = chain.fk(q_true)
        start = np.clip(q_true + rng.normal(0, 0.15, 6), chain.lower, chain.upper)  # as from the previous step
        r = chain.ik(pos, rot, start)
        got_pos, got_rot = chain.fk(r.q)
        assert r.ok, (r.pos_error, r.rot_error)
        assert np.linalg.norm(got_pos - pos) <= 1e-3
        assert Rotation.from_matrix(got_rot.T @ rot).magnitude() <= 0.01
        reached += r.ok
    assert reached == 40


@settings(max_examples=60, deadline=None)
@given(target=st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3),
       turn=st.lists(st.floats(-3.2, 3.2), min_size=3, max_size=3),
       start=st.lists(st.floats(-4.0, 4.0), min_size=6, max_size=6))
def test_inverse_kinematics_never_leaves_the_joint_limits(chain, target, turn, start):
    """Reachable or not (a target 1.5 m away is out of reach), from any start, even one outside
    the limits: the answer is inside them, and an unreached pose says so."""
    r = chain.ik(np.asarray(target), Rotation.from_rotvec(turn).as_matrix(), np.asarray(start))
    assert chain.within_limits(r.q)
    if np.linalg.norm(np.asarray(target) - np.add(ARM_BASE, [0, 0, 0.267])) > 1.3:
        assert not r.ok


def test_a_bad_model_or_site_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        Chain(tmp_path / "none.xml", "tcp")
    (tmp_path / "bad.xml").write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(ValueError, match="robot model"):
        Chain(tmp_path / "bad.xml", "tcp")
    (tmp_path / "arm.xml").write_text(_xml())
    with pytest.raises(ValueError, match="no site 'flange'"):
        Chain(tmp_path / "arm.xml", "flange")
    with pytest.raises(ValueError, match="no hinge or slide joint 'j9'"):
        Chain(tmp_path / "arm.xml", "tcp", joints=["j0", "j9"])
