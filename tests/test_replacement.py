"""The hand-back action replacement study (paper, App. "Hand-Back Action Replacement"): the
policy's actions are replaced from the first transport landing on (G8) and never before, the
detectors keep reading the policy's chunk, and the default and hold actions do what the
appendix says."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_guidance import PROFILE, _run_transport, _side, _toward, _wxyz, stats  # noqa: F401  (fixture)

from proxy.guidance import GuidanceConfig, GuidanceEngine
from sim_clients.benchmark.run import proxy_flags


def _engines(stats, mode):
    """The full method and the replacement `mode`, fed the same inputs up to a hand-back."""
    out = []
    for replace in ("none", mode):
        engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE, replace=replace))
        out.append(engine)
    return out


def test_nothing_is_replaced_before_the_first_landing(stats):
    """Both engines see the same observations and chunks: an S4 transport, run to its landing.
    Every decision is the same until the landing; the first policy chunk after it is not."""
    full, hold = _engines(stats, "hold")
    side = _side()
    for e in (full, hold):
        e.observe(side)
    habitual = _toward(full, side["reguide/ee_pos"], (-0.15, 0.0, 0.06))
    a, b = full.on_chunk(habitual), hold.on_chunk(habitual)
    assert a.info["mode"] == b.info["mode"] == "transport"
    np.testing.assert_array_equal(a.chunk, b.chunk)
    ee, rot = np.asarray(side["reguide/ee_pos"], float), Rotation.identity()
    for _ in range(60):
        obs = side | {"reguide/ee_pos": ee, "reguide/ee_quat": _wxyz(rot)}
        a, b = full.observe(obs), hold.observe(obs)
        assert a.query == b.query and "replaced" not in b.info
        if a.query:
            break
        np.testing.assert_array_equal(a.chunk, b.chunk)
        for row in a.chunk[:5]:
            ee = ee + full.kappa_p * PROFILE.pos_scale * row[:3]
            rot = Rotation.from_rotvec(full.kappa_r * PROFILE.rot_scale * row[3:6]) * rot
    assert "hand-back" in a.info["cause"] and not full.replacement.active and hold.replacement.active
    policy = _toward(full, ee, ee + [0.0, 0.0, -0.03])
    a, b = full.on_chunk(policy), hold.on_chunk(policy)
    assert a.info["mode"] == b.info["mode"] == "policy" and "replaced" not in a.info and b.info["replaced"] == "hold"
    assert not np.array_equal(a.chunk, b.chunk)


@pytest.mark.parametrize("mode", ["hold", "default"])
def test_from_the_landing_on_the_policy_is_replaced_and_still_read(stats, mode):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE, replace=mode))
    side = _side()
    engine.observe(side)
    engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06)))
    d, ee, rot = _run_transport(engine, side)                  # G8: landed, the policy is queried
    assert "hand-back" in d.info["cause"]
    target = engine.corridor
    # the policy heads off to the habitual box again: S3 still reads its chunk ...
    habitual = _toward(engine, ee, (-0.15, 0.0, 0.06))
    out = engine.on_chunk(habitual)
    assert out.info["referent"] == "box_2" and out.info["first_hand_back"] == "before grasp"
    assert out.info["mode"] == "policy"   # S4 fires, but a second transport needs a certificate (G10)
    assert out.info["replaced"] == mode
    rows = out.chunk.astype(float)
    # ... but what is sent is not the policy's
    assert not np.allclose(rows, habitual)
    if mode == "hold":   # zero motion, the landed approach transport's open gripper
        np.testing.assert_array_equal(rows[:, :6], 0.0)
        np.testing.assert_array_equal(rows[:, 6], PROFILE.grip_open)
        return
    # default: the landing's xy and orientation held, descending to the grasp height by steps
    pos = ee.copy()
    for row in rows:
        step = engine.kappa_p * PROFILE.pos_scale * row[:3]
        assert np.linalg.norm(step) <= engine.s * (1 + 1e-6)
        pos = pos + step
        np.testing.assert_allclose(pos[:2], ee[:2], atol=1e-9)
    assert pos[2] <= ee[2] and pos[2] >= target.grasp[2] - 1e-9
    np.testing.assert_allclose(rows[:, 3:6], 0.0, atol=1e-9)
    assert np.all(rows[:, 6] == PROFILE.grip_open)                 # still above the grasp height
    at_grasp = np.r_[ee[:2], target.grasp[2]]
    engine.observe(side | {"reguide/ee_pos": at_grasp, "reguide/ee_quat": _wxyz(Rotation.from_matrix(rot))})
    closed = engine.on_chunk(_toward(engine, at_grasp, at_grasp + [0, 0, 0.1]))
    assert closed.info["mode"] == "policy" and np.all(closed.chunk[:, 6] == PROFILE.grip_close)  # close and hold


def test_a_new_episode_starts_without_replacement(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE, replace="hold"))
    side = _side()
    engine.observe(side)
    engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06)))
    _run_transport(engine, side)
    assert engine.replacement.active
    engine.observe(_side(episode="e2", ee=(0.1, 0.0, 0.25)))
    assert not engine.replacement.active and engine.first_hand_back is None


def test_bench_methods_name_the_study_and_bad_ones_are_refused():
    assert proxy_flags("reguide") == ["--beyond", "none"]
    assert proxy_flags("reguide:replace=default") == ["--replace", "default", "--beyond", "none"]
    assert proxy_flags("reguide:A1+A6") == ["--ablation", "A1,A6", "--beyond", "none"]
    for bad in ("reguide:replace=never", "guided", "reguide:", "reguide:A9"):
        with pytest.raises(ValueError):
            proxy_flags(bad)
    with pytest.raises(ValueError, match="replace="):
        GuidanceConfig(profile=PROFILE, replace="sometimes")
