"""Perception grounding (the grounding issue): the camera model against MuJoCo's own, depth
back-projection on a rendered scene, the `geometric` registration of every cell's first initial
state, spatial phrases, and bad input named."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from proxy.grounding import Camera, GroundingError, phrases
from proxy.grounding.register import Declared, RegistrationError
from proxy.grounding.scene import register_scene
from sim_clients.cells import CELLS, get_cell, initial_state
from sim_clients.env import TabletopEnv
from sim_clients.perception import declared, render_rgbd

SIZE = 224


@pytest.fixture(scope="module")
def scene():
    env = TabletopEnv(get_cell("O2").task.layout)
    env.reset(initial_state(get_cell("O2"), 0))
    return env


def _selected(env, rng, n):
    """Pixels and the world points MuJoCo's own picking (`mjv_select`, its camera model) finds
    through their centres."""
    m, d = env.model, env.data
    scn, opt, pert, cam = mujoco.MjvScene(m, maxgeom=4000), mujoco.MjvOption(), mujoco.MjvPerturb(), mujoco.MjvCamera()
    cam.type, cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA,
                                                                                 "agentview")
    mujoco.mjv_updateScene(m, d, opt, pert, cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
    out = []
    while len(out) < n:
        u, v = (int(x) for x in rng.integers(0, SIZE, 2))
        point, ids = np.zeros((3, 1)), [np.zeros((1, 1), np.int32) for _ in range(3)]
        if mujoco.mjv_select(m, d, opt, 1.0, (u + 0.5) / SIZE, 1 - (v + 0.5) / SIZE, scn, point, *ids) >= 0:
            out.append((u, v, point[:, 0]))
    return out


def test_the_camera_model_agrees_with_mujocos(scene):
    """A point MuJoCo picks through a pixel's centre projects back onto that centre, and the
    pixel back-projected at that point's depth is the point, to 1e-6 m."""
    cam = Camera.from_mujoco(scene.model, scene.data, "agentview", SIZE, SIZE)
    for u, v, p in _selected(scene, np.random.default_rng(0), 60):
        uv, z = cam.project(p[None])
        np.testing.assert_allclose(uv[0], [u + 0.5, v + 0.5], atol=1e-4)
        depth = np.full((SIZE, SIZE), np.nan)
        depth[v, u] = z[0]
        np.testing.assert_allclose(cam.back_project(depth)[v, u], p, atol=1e-6)


def test_a_rendered_depth_image_back_projects_onto_the_scene(scene):
    """MuJoCo's depth render, back-projected, lies on the surfaces MuJoCo picks: 95 % of the
    pixels within 1e-6 m (the rest are silhouette pixels, within a millimetre)."""
    cam = Camera.from_mujoco(scene.model, scene.data, "agentview", SIZE, SIZE)
    renderer = mujoco.Renderer(scene.model, SIZE, SIZE)
    renderer.enable_depth_rendering()
    renderer.update_scene(scene.data, camera="agentview")
    points = cam.back_project(renderer.render())
    renderer.close()
    err = np.array([np.linalg.norm(points[v, u] - p) for u, v, p in _selected(scene, np.random.default_rng(1), 200)])
    assert np.percentile(err, 95) <= 1e-6 and err.max() <= 1e-3


def test_bad_camera_input_is_named():
    pose = np.eye(4)
    with pytest.raises(GroundingError, match="not a rigid transform"):
        Camera(300, 300, 112, 112, SIZE, SIZE, np.diag([1.0, 2.0, 1.0, 1.0]))
    with pytest.raises(GroundingError, match="finite 4x4"):
        Camera(300, 300, 112, 112, SIZE, SIZE, np.full((4, 4), np.nan))
    with pytest.raises(GroundingError, match="positive focal"):
        Camera(0, 300, 112, 112, SIZE, SIZE, pose)
    cam = Camera(300, 300, 112, 112, SIZE, SIZE, pose)
    with pytest.raises(GroundingError, match="depth image of shape"):
        cam.back_project(np.ones((10, 10)))
    depth = np.ones((SIZE, SIZE))
    depth[0, :3] = [np.nan, 0.0, -1.0]
    points = cam.back_project(depth)
    assert np.isnan(points[0, :3]).all() and np.isfinite(points[1:]).all()


REGISTRATION_ERROR = (0.01, 0.026)
"""[m] The median and p90 of the horizontal registration error the issue states (the paper's
robot figure)."""


@pytest.fixture(scope="module")
def registered():
    """The first initial state of every cell, rendered at 512 px and registered."""
    out = {}
    for name, cell in CELLS.items():
        env = TabletopEnv(cell.task.layout)
        env.reset(initial_state(cell, 0))
        rgb, depth, cam = render_rgbd(env)
        c = cell.task.clauses[0]
        try:
            reg = register_scene(rgb, depth, cam, declared(cell.task.layout), (c.object, c.destination),
                                 cell.instruction)
        except RegistrationError as exc:
            out[name] = exc
            continue
        out[name] = {n: float(np.linalg.norm(reg[n].pos[:2] - env.box(n)[0][:2])) for n in (c.object, c.destination)}
    return out


def test_the_geometric_registration_finds_the_instructed_referents_within_the_stated_error(registered):
    """Every cell's instructed object and destination register; the wooden cabinet too, though
    it stands against the wall behind the table (what stands beyond the table's extent is not
    on it)."""
    assert all(isinstance(r, dict) for r in registered.values()), registered
    errors = [e for r in registered.values() for e in r.values()]
    assert np.median(errors) <= REGISTRATION_ERROR[0] and np.percentile(errors, 90) <= REGISTRATION_ERROR[1]


def test_a_spatial_phrase_picks_the_instructed_one_of_two_bowls(registered):
    """O8: "the black bowl from table center", beside a second black bowl of the same geometry."""
    assert registered["O8"]["akita_black_bowl_1"] <= REGISTRATION_ERROR[1]
    assert phrases.pick("the bowl next to the stove", "bowl", {"a": np.zeros(3), "b": np.array([-0.2, 0.3, 0])},
                        {"stove": np.array([-0.2, 0.32, 0.0])}) == "b"
    assert phrases.pick("the zone on the right", "zone", {"a": np.zeros(3), "b": np.array([0.2, 0, 0])}, {}) == "b"
    assert phrases.pick("put the bowl on the plate", "bowl", {"a": np.zeros(3), "b": np.ones(3)}, {}) is None


def test_bad_declarations_are_named():
    with pytest.raises(GroundingError, match="kind 'shelf'"):
        Declared("x", "shelf", 0.1, (0.1, 0.1))
    with pytest.raises(GroundingError, match="positive height"):
        Declared("x", "object", 0.0, (0.1, 0.1))
    with pytest.raises(GroundingError, match="nothing is declared"):
        register_scene(np.zeros((SIZE, SIZE, 3), np.uint8), np.ones((SIZE, SIZE)),
                       Camera(300, 300, 112, 112, SIZE, SIZE, np.eye(4)), [], (), "")
