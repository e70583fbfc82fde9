"""Perception grounding (the grounding issue): the camera model against MuJoCo's own, depth
back-projection on a rendered scene, the `geometric` registration of every cell's first initial
state, spatial phrases, and bad input named."""

from __future__ import annotations

from dataclasses import replace

import mujoco
import numpy as np
import pytest

from perception import Camera, GroundingError, phrases
from perception.detect import Detection, make, vocabulary
from perception.refine import ARRIVAL_STEP, Estimates, in_view, tool_camera
from perception.register import Declared, RegistrationError
from perception.scene import register_scene
from sim_clients.cells import CELLS, get_cell, initial_state
from sim_clients.env import TabletopEnv
from sim_clients.perception import OracleSeg, declared, render_rgbd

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


def _register_all(spec: str) -> dict:
    """The first initial state of every cell, rendered at 512 px and registered with detector
    `spec`: the instructed object's and destination's horizontal errors [m], or the failure."""
    out = {}
    for name, cell in CELLS.items():
        env = TabletopEnv(cell.task.layout)
        env.reset(initial_state(cell, 0))
        rgb, depth, cam = render_rgbd(env)
        c = cell.task.clauses[0]
        decl = declared(cell.task.layout)
        detector = make(spec, oracle_seg=lambda env=env, decl=decl: OracleSeg(env, {d.name: d for d in decl}))
        try:
            reg = register_scene(rgb, depth, cam, decl, (c.object, c.destination), cell.instruction,
                                 detector=detector)
        except RegistrationError as exc:
            out[name] = exc
            continue
        out[name] = {n: float(np.linalg.norm(reg[n].pos[:2] - env.box(n)[0][:2])) for n in (c.object, c.destination)}
    return out


@pytest.fixture(scope="module")
def registered():
    return _register_all("geometric")


def test_the_geometric_registration_finds_the_instructed_referents_within_the_stated_error(registered):
    """Every cell's instructed object and destination register; the wooden cabinet too, though
    it stands against the wall behind the table (what stands beyond the table's extent is not
    on it)."""
    assert all(isinstance(r, dict) for r in registered.values()), registered
    errors = [e for r in registered.values() for e in r.values()]
    assert np.median(errors) <= REGISTRATION_ERROR[0] and np.percentile(errors, 90) <= REGISTRATION_ERROR[1]


def test_the_oracle_segmentation_detector_registers_every_cell_too():
    """``oracle-seg``: the simulator's segmentation as the detections (masks, one phrase each),
    everything after detection as with ``geometric``; within the same stated error."""
    out = _register_all("oracle-seg")
    assert all(isinstance(r, dict) for r in out.values()), out
    errors = [e for r in out.values() for e in r.values()]
    assert np.median(errors) <= REGISTRATION_ERROR[0] and np.percentile(errors, 90) <= REGISTRATION_ERROR[1]


def test_detector_specs_and_vocabularies_are_checked():
    assert make("geometric") is None
    for spec, why in (("yolo", "unknown detector 'yolo'"), ("oracle-seg", "only a simulated client"),
                      ("owlv2:", "needs its checkpoint folder"),
                      ("grounding-dino:/no/such/dir", "no checkpoint folder")):
        with pytest.raises(GroundingError, match=why):
            make(spec)
    with pytest.raises(GroundingError, match="vocabulary is empty"):
        vocabulary([])
    with pytest.raises(GroundingError, match="non-empty string"):
        vocabulary(["bowl", " "])
    assert vocabulary(["Black Bowl", "plate", "black bowl"]) == ["black bowl", "plate"]
    box = Detection("bowl", 0.9, (1.0, 0.0, 3.0, 2.0))
    assert box.region(3, 4).sum() == 4 and box.region(3, 4)[0, 1:3].all()


def test_a_detection_of_another_phrase_does_not_register_an_instance(scene):
    """A declared bowl takes no segment an image detector labelled ``plate``, however well its
    geometry fits (the identity comes from the detector), and takes it when labelled ``bowl``."""
    layout = get_cell("O2").task.layout
    decl = declared(layout)
    rgb, depth, cam = render_rgbd(scene)
    truth = OracleSeg(scene, {d.name: d for d in decl}).detect(rgb, vocabulary([d.word for d in decl]))
    bowl = next(d for d in decl if d.word == "bowl")

    class Relabel:
        spec = "test"

        def __init__(self, label):
            self.label = label

        def detect(self, rgb, vocab):
            return [replace(x, label=self.label) if x.label == "bowl" else x for x in truth]

    assert bowl.name in register_scene(rgb, depth, cam, decl, (), "", False, Relabel("bowl"))
    assert bowl.name not in register_scene(rgb, depth, cam, decl, (), "", False, Relabel("plate"))


def test_depth_without_valid_points_is_named():
    cam = Camera(300, 300, 112, 112, SIZE, SIZE, np.eye(4))
    decl = [Declared("bowl_1", "object", 0.05, (0.1, 0.1))]
    for depth in (np.zeros((SIZE, SIZE)), np.full((SIZE, SIZE), np.nan)):
        with pytest.raises(GroundingError, match="too few valid points"):
            register_scene(np.zeros((SIZE, SIZE, 3), np.uint8), depth, cam, decl, ("bowl_1",), "")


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
    with pytest.raises(GroundingError, match="declares no geometry"):
        Declared("x", "object", float("nan"), (0.1,))
    with pytest.raises(GroundingError, match="nothing is declared"):
        register_scene(np.zeros((SIZE, SIZE, 3), np.uint8), np.ones((SIZE, SIZE)),
                       Camera(300, 300, 112, 112, SIZE, SIZE, np.eye(4)), [], (), "")


def test_wrist_fixes_are_gated_and_arrival_corrections_bounded():
    """The robot's protocol (the grounding appendix): a wrist fix is taken within 0.10 m of the
    base estimate for an object and 0.25 m for a destination, never beyond; at arrival the
    estimate moves toward the measurement by at most 60 mm."""
    est = Estimates({"mug_1": "object", "plate_1": "fixture"})
    est.set_base("mug_1", np.zeros(3), 0.0)
    est.set_base("plate_1", np.zeros(3), 0.0)
    assert est.fix("mug_1", np.array([0.09, 0.0, 0.0]), 0.1) and est.now["mug_1"][1] == 0.1
    assert not est.fix("mug_1", np.array([0.0, 0.11, 0.0]), 0.0)
    np.testing.assert_allclose(est.now["mug_1"][0], [0.09, 0.0, 0.0])
    assert est.fix("plate_1", np.array([0.0, 0.24, 0.0]), 0.0) and not est.fix("plate_1", np.array([0.26, 0, 0]), 0)
    assert not est.fix("unknown", np.zeros(3), 0.0)
    moved = est.arrive("mug_1", np.array([0.09, 0.2, 0.0]))
    assert moved == pytest.approx(ARRIVAL_STEP)
    np.testing.assert_allclose(est.now["mug_1"][0], [0.09, ARRIVAL_STEP, 0.0])
    assert est.arrive("mug_1", np.array([0.09, 0.07, 0.0])) == pytest.approx(0.01)
    assert [u.accepted for u in est.updates] == [True, False, True, False, True, True]


def test_the_wrist_camera_posed_from_the_tool_is_mujocos_wrist_camera():
    """The wrist image paired with the tool pose at its capture: the tool pose composed with the
    hand-eye transform is the camera MuJoCo renders, and what lies under it is in view."""
    from sim_clients.perception import _hand_eye, _tool_pose

    scene = TabletopEnv(get_cell("A1").task.layout)
    scene.reset(initial_state(get_cell("A1"), 0))
    hand_eye = _hand_eye(scene)
    scene.step(np.r_[0.5, 0.3, -0.2, 0.0, 0.0, 0.3, -1.0])   # the hand moves and turns
    mujoco.mj_forward(scene.model, scene.data)   # the cameras' poses at the state the hand reads
    tool = _tool_pose(scene)
    truth = Camera.from_mujoco(scene.model, scene.data, "wrist", 64, 64)
    cam = tool_camera(truth.fx, truth.fy, truth.cx, truth.cy, 64, 64, tool, hand_eye)
    np.testing.assert_allclose(cam.world_from_camera, truth.world_from_camera, atol=1e-9)
    below = cam.position + cam.rotation[:, 2] * 0.2
    assert in_view(cam, below, np.full(3, 0.01)) and not in_view(cam, cam.position - cam.rotation[:, 2] * 0.2,
                                                                  np.full(3, 0.01))



def test_a_grasp_that_missed_is_seen_once_the_hand_has_lifted():
    """Perception in the episode client: fingers closed beside the object looked like a grasp
    (the estimate would have flown with the hand); once the hand has risen, the agent view
    still registers the object where it was, so it is no longer held, and stays there."""
    from perception.track import Hold
    from sim_clients.perception import PerceivedScene

    cell = get_cell("O2")
    env = TabletopEnv(cell.task.layout)
    env.reset(initial_state(cell, 0))
    scene = PerceivedScene(env, cell, wrist=False)
    name = cell.task.clauses[0].object
    rest = scene.poses[name][0].copy()
    env.data.qpos[env.hand.qadr[:3]] = rest + [0.12, 0.0, 0.0]   # beside it, fingers closing on nothing
    mujoco.mj_forward(env.model, env.data)
    scene.tracker.held = Hold(name, np.array([-0.12, 0.0, 0.0]), 0.0, 0.0, rest, float(rest[2]))
    env.data.qpos[env.hand.qadr[2]] = rest[2] + 0.12   # lifted
    mujoco.mj_forward(env.model, env.data)
    scene.tracker.track()
    assert scene.tracker.held is None and np.linalg.norm(scene.poses[name][0][:2] - rest[:2]) <= 0.01


def test_a_hand_that_arrives_with_closed_fingers_has_not_grasped_and_the_grasp_box_is_the_objects_own():
    """The tracker's hold (issue 30, item 1): the widest opening counts from when the TCP came
    into the object's box grown by `GRASP_MARGIN`, and that box is the object's per axis (not
    its largest half in every direction: a TCP beside a tall bottle is not at it)."""
    from perception.track import GRASP_MARGIN, Reach, closed_on, in_grasp_box

    centre, half = np.array([0.0, 0.0, 0.1]), np.array([0.035, 0.035, 0.1])
    beside = np.array([0.09, 0.0, 0.1])   # 5.5 cm beyond its side, within its half height
    assert not in_grasp_box(beside, centre, half) and in_grasp_box(centre + [0.04, 0, 0], centre, half)
    reach = Reach()
    assert reach.widest("bottle", beside, 0.08, centre, half) is None
    assert reach.widest("bottle", centre, 0.02, centre, half) == 0.02   # it comes in already closed
    assert not closed_on(0.02, 0.02, 0.07)
    again = Reach()
    assert again.widest("bottle", centre, 0.08, centre, half) == 0.08    # open at the object ...
    widest = again.widest("bottle", centre, 0.055, centre, half)   # ... then closing on it
    assert widest == 0.08 and closed_on(0.08 - GRASP_MARGIN - 0.01, widest, 0.07)


def test_a_lifted_tall_object_is_still_held_and_the_hand_reaching_into_an_object_is_no_wrist_fix():
    """A tall object lifted by its neck stands in the same column, its lower part in view: the
    check for a missed grasp sees its segment's bottom risen with the hand and keeps the hold.
    And the hand's box against an instance's: a view of one the hand reaches into is no fix."""
    from perception.refine import hand_overlaps
    from perception.track import Hold
    from sim_clients.perception import HAND_BOX, PerceivedScene

    cell = get_cell("B3")
    env = TabletopEnv(cell.task.layout)
    env.reset(initial_state(cell, 0))
    scene = PerceivedScene(env, cell, wrist=False)
    name = cell.task.clauses[0].object
    rest = scene.poses[name][0].copy()
    top = rest[2] + scene.tracker.declared[name].height / 2
    grasp = np.array([rest[0], rest[1], top - 0.03])
    lift = 0.09
    a = env._qadr[name]
    env.data.qpos[a + 2] += lift   # the bottle rises with the hand
    env.data.qpos[env.hand.qadr[:3]] = grasp + [0.0, 0.0, lift]
    mujoco.mj_forward(env.model, env.data)
    opening = float(env.hand.gripper(env.data))   # the fingers as they are: neither opening nor closing
    scene.tracker.held = Hold(name, grasp - rest, 0.0, opening, rest, float(grasp[2]), grasp[:2].copy())
    scene.tracker.track()
    assert scene.tracker.held is not None and scene.poses[name][0][2] > rest[2] + lift / 2
    tool = np.eye(4)
    tool[:3, 3] = grasp
    half = np.array([0.035, 0.035, (top - rest[2])])
    assert hand_overlaps(tool, *HAND_BOX, rest, half)
    tool[:3, 3] = grasp + [0.0, 0.0, 0.15]   # at a pre-contact configuration over it
    assert not hand_overlaps(tool, *HAND_BOX, rest, half)


def test_a_square_top_registers_its_turn_and_a_round_or_narrow_one_none():
    """A square footprint (the milk carton) has a yaw modulo a quarter turn, read from the
    smallest box about its top; a disc's top or a bottle's cap, narrower than the footprint,
    shows none (issue 30, item 1: v10 grasped no carton handed back 11 degrees off)."""
    from perception.register import _square_yaw

    rng = np.random.default_rng(0)
    square = rng.uniform(-0.035, 0.035, (800, 2))
    for deg in (-11.0, 0.0, 30.0, 52.0):
        a = np.radians(deg)
        turned = square @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
        want = (a + np.pi / 4) % (np.pi / 2) - np.pi / 4
        assert abs(_square_yaw(turned, 0.07) - want) <= np.radians(1.5), deg
    r, t = 0.035 * np.sqrt(rng.uniform(0, 1, 800)), rng.uniform(0, 2 * np.pi, 800)
    assert _square_yaw(np.c_[r * np.cos(t), r * np.sin(t)], 0.07) == 0.0
    assert _square_yaw(square[:100] * 0.3, 0.07) == 0.0   # a cap a third of the declared side
