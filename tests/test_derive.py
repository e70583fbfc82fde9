"""Guidance for a client that sends only openpi's keys (the proxy derives the side channel):
client profiles against the simulator's own cameras and state, the instruction parser on every
cell's instruction and on bad prompts, episode boundaries from each of their three signals, and
the monocular registration's geometry."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from perception.camera import Camera
from perception.language import ParseError, parse
from perception.monocular import Registration as _Registration
from perception.segment import Plane
from perception.silhouette import Solid, fit, hull_mask, silhouette
from proxy.derive.episodes import JUMP_FLOOR, Episodes
from proxy.derive.profile import PRESETS, load_profile, parse_profile
from proxy.derive.vocabulary import load_aliases, vocabulary
from proxy.errors import ConfigError
from sim_clients.cells import CELLS, get_cell, initial_state
from sim_clients.env import TabletopEnv


@pytest.fixture(scope="module")
def sim_profile():
    return load_profile("reguide-sim")


def test_every_preset_loads():
    for name in PRESETS:
        assert load_profile(name).cameras["base"].key == "observation/image"


def test_the_reguide_sim_preset_projects_a_known_point_onto_its_pixel(sim_profile):
    """The preset's base camera, through the client's transform, against the simulator's own
    camera model and its render: a world point lands on the same pixel, and the pixel of a box's
    centre shows that box in MuJoCo's segmentation render."""
    cell = get_cell("O2")
    env = TabletopEnv(cell.task.layout)
    env.reset(initial_state(cell, 0))
    mujoco.mj_forward(env.model, env.data)
    truth = Camera.from_mujoco(env.model, env.data, "agentview", 224, 224)
    cam = sim_profile.camera("base")
    points = np.array([env.box(e.name)[0] for e in cell.task.layout.entities])
    uv, _ = cam.project(points)
    np.testing.assert_allclose(uv, truth.project(points)[0], atol=1e-6)
    renderer = env.renderer(224)
    renderer.enable_segmentation_rendering()
    renderer.update_scene(env.data, camera="agentview")
    seg = renderer.render()
    renderer.disable_segmentation_rendering()
    for e, (u, v) in zip(cell.task.layout.entities, uv):
        geom = seg[int(v), int(u), 0]
        assert env.model.geom_bodyid[geom] == env.body[e.name], e.name


def test_a_state_vector_decodes_to_the_tool_pose_the_simulator_reports(sim_profile):
    cell = get_cell("A1")
    env = TabletopEnv(cell.task.layout)
    env.reset(initial_state(cell, 3))
    rng = np.random.default_rng(0)
    for _ in range(25):
        env.step(np.r_[rng.uniform(-1, 1, 6), rng.choice([-1.0, 1.0])])
        pos, rot, opening = sim_profile.tool_pose(env.proprio())
        np.testing.assert_allclose(pos, env.hand.pos(env.data), atol=1e-9)
        np.testing.assert_allclose(rot, env.hand.rotation(env.data).as_matrix(), atol=1e-9)
        assert opening == pytest.approx(env.hand.gripper(env.data), abs=1e-9)
    mujoco.mj_forward(env.model, env.data)   # the wrist camera: the tool pose and the hand-eye transform
    tool = np.eye(4)
    tool[:3, :3], tool[:3, 3] = rot, pos
    np.testing.assert_allclose(sim_profile.camera("wrist", tool).world_from_camera,
                               Camera.from_mujoco(env.model, env.data, "wrist", 224, 224).world_from_camera, atol=1e-6)


def test_a_flip_and_resize_fold_into_the_camera_that_sees_the_image_sent():
    """openpi's LIBERO example mirrors and resizes with padding: a point projected through the
    profile's camera, on the image with the flip undone, is where the pinhole put it, scaled."""
    base = json.loads(json.dumps(_profile_dict()))
    base["cameras"]["base"]["transform"] = {"flip": "both", "resize_with_pad": 100}
    base["cameras"]["base"]["intrinsics"] = {"fx": 200.0, "fy": 200.0, "cx": 128.0, "cy": 96.0, "width": 256,
                                             "height": 192}
    p = parse_profile(base)
    pinhole = Camera(200.0, 200.0, 128.0, 96.0, 256, 192, np.eye(4))
    point = np.array([[0.1, -0.05, 1.0]])
    u, v = pinhole.project(point)[0][0]
    image = np.zeros((192, 256, 3), np.uint8)
    image[int(v), int(u)] = 255
    sent = image[::-1, ::-1]   # the client's flip; its resize_with_pad: scale 100/256, pad 12.5 rows
    cam = p.camera("base")
    uu, vv = cam.project(point)[0][0]
    assert (uu, vv) == pytest.approx((u * 100 / 256, v * 100 / 256 + (100 - int(192 * 100 / 256)) // 2))
    assert np.argwhere(p.image("base", sent)[..., 0])[0].tolist() == [int(v), int(u)]


def _profile_dict() -> dict:
    return json.loads(json.dumps({
        "format": "reguide-client", "version": 1, "prompt": "prompt",
        "state": {"key": "observation/state", "position": [0, 1, 2],
                  "rotation": {"columns": [3, 4, 5], "convention": "axis_angle"},
                  "gripper": {"columns": [6, 7], "weights": [1, -1]}},
        "cameras": {"base": {"key": "observation/image",
                             "intrinsics": {"fx": 100, "fy": 100, "cx": 64, "cy": 64, "width": 128, "height": 128},
                             "world_from_camera": np.eye(4).tolist()}},
        "support": {"height": 0.0}}))


@pytest.mark.parametrize("change,field", [
    (lambda d: d.pop("prompt"), "missing prompt"),
    (lambda d: d["state"]["rotation"].update(convention="rodrigues"), "state.rotation.convention"),
    (lambda d: d["state"].update(position=[0, 1]), "state.position"),
    (lambda d: d["cameras"]["base"].update(world_from_camera=np.diag([1.0, 2, 1, 1]).tolist()),
     "cameras.base.world_from_camera is not a rigid"),
    (lambda d: d["cameras"]["base"]["intrinsics"].update(fx=-1), "cameras.base.intrinsics"),
    (lambda d: d["cameras"]["base"].update(tool_from_camera=np.eye(4).tolist()), "one of world_from_camera"),
    (lambda d: d["cameras"]["base"].update(transform={"flip": "sideways"}), "transform.flip"),
    (lambda d: d["support"].pop("height"), "support.height"),
    (lambda d: d.update(version=7), "version 7"),
])
def test_a_malformed_profile_is_refused_naming_the_field(change, field):
    data = _profile_dict()
    parse_profile(data)
    change(data)
    with pytest.raises(ConfigError, match=field):
        parse_profile(data, "my.json")


def test_a_missing_profile_or_detector_is_refused_with_what_to_do(tmp_path):
    from proxy.derive.profile import segmenter_folder

    with pytest.raises(ConfigError, match="neither a preset"):
        load_profile(tmp_path / "nope.json")
    with pytest.raises(ConfigError, match="needs --detector fitted:DIR"):
        segmenter_folder(None, str(tmp_path / "mine.json"))


# -- the instruction parser ----------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_stats(sim_recording):
    from stats.schema import load

    return load(sim_recording / "stats.json")


@pytest.fixture(scope="module")
def vocab(sim_stats):
    return vocabulary(sim_stats)


def test_every_cell_instruction_parses_to_the_clauses_the_cell_declares(vocab, sim_stats):
    """Object phrase, destination class and region, relation, clause count, for all cells. An
    object the demonstrations never grasped and whose noun no demonstration names is unseen
    (no target); a familiar noun over a new geometry (C4's white bowl) resolves to its noun's
    type, and the grounding tells the geometry apart."""
    for name, cell in CELLS.items():
        types = {e.name: e.type for e in cell.task.layout.entities}
        parsed = parse(cell.instruction, vocab)
        assert len(parsed) == len(cell.task.clauses), name
        for p, c in zip(parsed, cell.task.clauses):
            assert (p.destination.target, p.destination.region, p.relation) == (types[c.destination], c.region,
                                                                                 c.relation), name
            want = types[c.object]
            if p.object.target is None:
                assert want not in sim_stats.types or sim_stats.types[want].demos == 0, name
            else:
                assert p.object.target == want or want.endswith(p.object.target), name
    c = parse(get_cell("O8").instruction, vocab)[0]
    assert (c.object.colours, c.object.spatial) == (("black",), "from table center")
    assert parse(get_cell("A5").instruction, vocab)[0].destination.spatial == "on the right"
    assert parse(get_cell("C2").instruction, vocab)[0].object.colours == ("yellow",)


def test_a_fixture_no_training_clause_placed_onto_takes_its_one_region(vocab, sim_stats):
    """No training task of this world puts anything in the drawer, whose one region is its top
    drawer: "in the drawer" means that region (LIBERO's stove and its cook region likewise); a
    class a training clause placed onto keeps the region it was placed onto."""
    assert "drawer" not in {c.cls for s in sim_stats.scenes.values() for t in s.tasks for c in t.clauses}
    assert list(sim_stats.fixtures["drawer"].regions) == ["top_drawer"]
    (c,) = parse("put the bowl in the drawer", vocab)
    assert (c.destination.target, c.destination.region) == ("drawer", "top_drawer")
    (c,) = parse("put the bowl on the stove", vocab)
    assert c.destination.region == "burner"


def test_two_clause_and_pick_up_instructions(vocab):
    two = parse("put the white mug on the plate and put the alphabet soup in the basket", vocab)
    assert [(c.object.target, c.destination.target, c.relation) for c in two] == [
        ("mug", "plate", "on"), ("can", "basket", "in")]
    one = parse("Pick up the ketchup, and place it into the basket.", vocab)
    assert [(c.object.target, c.destination.target, c.relation) for c in one] == [("jar", "basket", "in")]


def test_instructions_that_pick_without_up_are_mined_and_parsed():
    """LIBERO's BDDL language says "pick the alphabet soup and place it in the basket" (its
    datasets' instructions), where its example prompts say "pick up": both are read, and a
    destination named only by the training instructions (a movable basket, no fixture) is known."""
    from perception.language import mined

    vocab = mined([("pick the alphabet soup and place it in the basket", [("alphabet_soup", "basket")])],
                  {"alphabet_soup": ["alphabet_soup_1"], "milk": ["milk_1"]}, {}, {}, {})
    for prompt in ("pick up the milk and place it in the basket", "pick the alphabet soup and place it in the basket"):
        (c,) = parse(prompt, vocab)
        assert (c.destination.target, c.relation) == ("basket", "in") and c.object.target in ("milk", "alphabet_soup")


def test_libero_spatial_instructions_say_where_the_object_stands_and_pick_it():
    """LIBERO-Spatial (openpi's example's default suite): "the black bowl on the ramekin and place
    it on the plate" is the bowl, placed on the plate, and the phrase picks the bowl nearest the
    ramekin; "between the plate and the ramekin" the one nearest their midpoint; "next to the
    cookie box" finds the landmark labelled ``cookies``. Without such a phrase nothing is picked.
    LIBERO names the cabinet's drawers ``top_region`` ...: "the top drawer" is that region."""
    from perception.language import mined
    from perception.phrases import pick

    vocab = mined([("pick the akita black bowl from table center and place it on the plate",
                    [("akita_black_bowl", "plate")])],
                  {"akita_black_bowl": ["akita_black_bowl_1"], "glazed_rim_porcelain_ramekin": ["ramekin_1"],
                   "cookies": ["cookies_1"]}, {}, {}, {})
    bowls = {"a": np.array([0.0, 0.2, 0.9]), "b": np.array([0.2, -0.1, 0.9])}
    marks = {"ramekin": np.array([0.22, -0.12]), "plate": np.array([0.0, 0.0]), "cookies": np.array([-0.05, 0.25])}
    for where, want in (("on the ramekin", "b"), ("between the plate and the ramekin", "b"),
                        ("next to the cookie box", "a"), ("on the cookie box", "a")):
        text = f"pick up the black bowl {where} and place it on the plate"
        (c,) = parse(text, vocab)
        assert (c.object.target, c.object.spatial, c.destination.target, c.relation) == (
            "akita_black_bowl", where, "plate", "on")
        assert pick(text, "bowl", bowls, marks) == want, where
    assert pick("put the black bowl on the plate", "bowl", bowls, marks) is None
    cabinet = mined([], {"akita_black_bowl": ["akita_black_bowl_1"]}, {"wooden_cabinet": ["wooden_cabinet_1"]},
                    {"wooden_cabinet": ["top_region", "middle_region", "top_side"]}, {})
    (c,) = parse("put the black bowl in the top drawer of the wooden cabinet", cabinet)   # LIBERO's region names
    assert (c.destination.target, c.destination.region) == ("wooden_cabinet", "top_region")


@pytest.mark.parametrize("prompt,why", [("", "empty"), ("dance a little", "does not start with a verb"),
                                        ("put the bowl", "no relation word"),
                                        ("put the bowl on the moon", "none the demonstrations know")])
def test_a_prompt_it_cannot_read_raises_the_reason(vocab, prompt, why):
    with pytest.raises(ParseError, match=why):
        parse(prompt, vocab)


def test_an_alias_file_extends_the_vocabulary(vocab, tmp_path):
    with pytest.raises(ParseError):
        parse("put the cup on the dish", vocab)
    path = tmp_path / "aliases.json"
    path.write_text(json.dumps({"objects": {"cup": "mug"}, "destinations": {"dish": "plate"}}))
    c = parse("put the cup on the dish", load_aliases(path, vocab))[0]
    assert (c.object.target, c.destination.target) == ("mug", "plate")
    path.write_text(json.dumps({"things": {}}))
    with pytest.raises(ConfigError, match="unknown section"):
        load_aliases(path, vocab)


# -- episodes --------------------------------------------------------------------------------


def test_an_episode_starts_with_the_connection_a_new_prompt_and_a_jump():
    e = Episodes(7, step=0.0124, replan=5)
    at = np.zeros(3)
    first = e.observe("put the bowl on the plate", at)
    assert (first.new, first.why, first.episode) == (True, "connection", "s7-e1")
    assert not e.observe("put the bowl on the plate", at + [0.06, 0, 0]).new   # one replan's motion
    assert e.observe("put the bowl on the stove", at + [0.06, 0, 0]).why == "prompt"
    jump = e.observe("put the bowl on the stove", at + [0.06, 0.3, 0])
    assert jump.new and jump.why.startswith("jump") and jump.episode == "s7-e3"
    assert e.jump == pytest.approx(max(JUMP_FLOOR, 2.0 * 0.0124 * 5))


# -- monocular geometry ------------------------------------------------------------------------


def test_an_image_is_registered_from_its_largest_segments_only(monkeypatch):
    """A segmenter that has not learned the scene finds hundreds of specks: registration places
    the `MAX_SEGMENTS` largest, which `Segmenter.segments` lists first, and leaves the rest."""
    import perception.monocular as mono
    from perception.segmenter import UNKNOWN, Segment

    class Specks:
        labels: dict = {}

        def segments(self, rgb, exclude=None):
            masks = [np.zeros((224, 224), bool) for _ in range(3 * mono.MAX_SEGMENTS)]
            for k, m in enumerate(masks):
                m[k % 224, : 3 * mono.MAX_SEGMENTS - k] = True   # largest first
            return [Segment(UNKNOWN, m, int(m.sum()), np.zeros(3), 0.5) for m in masks]

    placed = []
    monkeypatch.setattr(mono, "_place", lambda seg, *args: placed.append(seg.pixels))
    mono.register_image(np.zeros((224, 224, 3), np.uint8), load_profile("reguide-sim").camera("base"),
                        Plane(0.0, 0.0, 0.0), Specks())
    assert placed == list(range(3 * mono.MAX_SEGMENTS, 2 * mono.MAX_SEGMENTS, -1))


def test_the_silhouette_fit_recovers_a_box_pose_from_its_own_projection():
    cam = load_profile("reguide-sim").camera("base")
    plane = Plane(0.0, 0.0, 0.0)
    vv, uu = np.mgrid[0:224, 0:224]
    grid = (uu.ravel() + 0.5, vv.ravel() + 0.5)
    for solid, pos, yaw in ((Solid((0.05, 0.02, 0.03)), (0.1, -0.05), 0.4), (Solid((0.04, 0.04, 0.1), True),
                                                                               (-0.2, 0.1), 0.0)):
        centre = np.array([*pos, solid.half[2]])
        mask = silhouette(cam, centre, yaw, solid, grid).reshape(224, 224)
        placed = fit(cam, mask, solid, plane)
        assert np.linalg.norm(placed.pos[:2] - centre[:2]) < 0.004 and placed.iou > 0.9
        hidden = hull_mask(cam, [[pos[0] - 0.2, pos[1] - 0.2, 0.0], [pos[0] + 0.2, pos[1] - 0.2, 0.0],
                                 [pos[0] + 0.2, pos[1] - 0.2, 2 * solid.half[2] * 0.6],
                                 [pos[0] - 0.2, pos[1] - 0.2, 2 * solid.half[2] * 0.6]], (224, 224))
        occluded = fit(cam, mask & ~hidden, solid, plane, hidden=hidden)   # its lower part hidden in front of it
        assert np.linalg.norm(occluded.pos[:2] - centre[:2]) < 0.006


def test_a_fragment_the_segmenter_is_unsure_of_joins_the_touching_component_of_its_colour():
    """An unseen box painted half as a known type, half as ``unknown``, is one segment; two
    components the network is sure of stay apart even where they touch in one colour, and an
    unsure one of another colour stays apart too."""
    from perception.segmenter import _merged

    rgb = np.zeros((40, 40, 3), np.uint8)
    rgb[:, :20] = (240, 140, 20)   # orange on the left half, blue on the right
    rgb[:, 20:] = (20, 60, 240)
    box = np.zeros((40, 40), bool)
    box[10:30, 5:15] = True
    top = np.zeros((40, 40), bool)
    top[5:10, 5:15] = True          # touches the box, same colour
    beside = np.zeros((40, 40), bool)
    beside[10:30, 15:20] = True     # touches the box, same colour
    blue = np.zeros((40, 40), bool)
    blue[10:30, 20:30] = True       # touches `beside`, another colour
    merged = _merged([(3, box), (1, top), (4, beside), (1, blue)], [True, False, True, False], rgb)
    masks = {int(m.sum()): (k, m) for k, m in merged}
    assert sorted(masks) == [100, 200, 250]
    k, whole = masks[250]
    assert k == 3 and np.array_equal(whole, box | top)   # the fragment joined the larger part, labelled as it
    assert masks[100][0] == 4 and masks[200][0] == 1     # sure `beside` and blue `blue` stay apart


def test_the_row_span_silhouette_is_the_hull_silhouette():
    """`fit` draws a solid row by row from where each row cuts the solid's projected edges; on
    a regular grid that is exactly the convex hull of its projected corners, for boxes at any
    yaw and for upright cylinders."""
    from perception.silhouette import silhouette_rows

    cam = load_profile("reguide-sim").camera("base")
    cols, rows = np.arange(60, 170) + 0.5, np.arange(90, 200) + 0.5
    vv, uu = np.meshgrid(rows, cols, indexing="ij")
    rng = np.random.default_rng(3)
    for solid in (Solid((0.05, 0.03, 0.02)), Solid((0.03, 0.03, 0.1), True), Solid((0.045, 0.02, 0.06))):
        for _ in range(40):
            centre = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.2, 0.1), solid.half[2]])
            yaw = rng.uniform(-math.pi, math.pi)
            hull = silhouette(cam, centre, yaw, solid, (uu.ravel(), vv.ravel())).reshape(vv.shape)
            assert hull.any() and np.array_equal(silhouette_rows(cam, centre, yaw, solid, cols, rows), hull)


def _painted_box(cam, centre, yaw, solid, top=(250, 220, 30), front=(215, 190, 25), table=(0, 0, 0)):
    """An image of a box standing at `centre`: its top face lit (`top`), the faces below it
    darker (`front`), on a table (black unless `table` says); and its silhouette."""
    vv, uu = np.mgrid[0:cam.height, 0:cam.width]
    grid = (uu.ravel() + 0.5, vv.ravel() + 0.5)
    whole = silhouette(cam, centre, yaw, solid, grid).reshape(vv.shape)
    lid = Solid((solid.half[0], solid.half[1], 1e-5))
    lit = silhouette(cam, centre + [0, 0, solid.half[2]], yaw, lid, grid).reshape(vv.shape)
    rgb = np.zeros((*vv.shape, 3), np.uint8)
    rgb[:] = table
    rgb[whole] = front
    rgb[lit] = top
    return rgb, whole


def test_a_lit_top_face_and_its_shaded_front_face_are_one_surface():
    """The segmenter may paint an unseen box's lit top and its darker front face as two unsure
    components: their colours are one paint under two shadings, so they join; a colour that is
    no shading of it (another hue, or the same hue far darker) stays apart, and so do two greys:
    a white object and the pale floor beside it are no shadings of one paint."""
    from perception.segmenter import same_surface

    top, front = np.array([1.0, 0.9, 0.11]), np.array([0.85, 0.76, 0.09])
    assert np.linalg.norm(top - front) > 0.12   # too far apart for the plain colour test
    assert same_surface(top, front) and same_surface(front, top)
    assert not same_surface(top, np.array([0.95, 0.55, 0.1]))   # orange
    assert not same_surface(top, top * 0.4)                      # a shadow far darker than a face
    pale = np.array([0.8, 0.8, 0.78])
    assert same_surface(pale, pale - 0.05) and not same_surface(pale, pale * 0.8)


def test_an_unseen_box_is_measured_from_its_faces_and_its_colour():
    """An object of no known type: the network's rough painting is tightened to the pixels of its
    colour (`colour_mask`), and its height and depth are read off the edge between its lit top
    and its front face (`measure` with the image), so a flat book is neither measured square nor
    placed deeper than it stands, also under a camera that looks along no world axis (LIBERO's
    looks along -x); without the image, the old measure (a square footprint)."""
    from scipy import ndimage

    import perception.monocular as mono
    from perception.segmenter import UNKNOWN, Segment, colour_mask
    from perception.silhouette import measure

    class Model:
        labels: dict = {}

    for preset, at, turn in (("reguide-sim", (-0.05, -0.15), 0.0), ("libero-openpi", (-0.05, 0.05), math.pi / 2)):
        profile = load_profile(preset)
        cam, plane = profile.camera("base"), Plane(0.0, 0.0, profile.support_height)
        for half, yaw in (((0.05, 0.03, 0.0125), 0.1), ((0.045, 0.02, 0.06), -0.15)):   # a book, a tall box
            solid = Solid(half)
            centre = np.array([*at, plane.c + half[2]])
            rgb, whole = _painted_box(cam, centre, turn + yaw, solid)
            rough = ndimage.binary_dilation(whole, iterations=2) & ~ndimage.binary_erosion(whole, iterations=6)
            rough |= ndimage.binary_erosion(whole, iterations=2)   # the network's painting: too wide, eroded corners
            seg = Segment(UNKNOWN, rough, int(rough.sum()), np.median(rgb[whole], axis=0) / 255.0, 0.4)
            mask = colour_mask(rgb, seg)
            assert np.count_nonzero(mask ^ whole) < 0.05 * whole.sum()
            measured = measure(cam, mask, plane, rgb)
            assert abs(measured.height - 2 * half[2]) < 0.006
            assert abs(measured.half[1] - half[1]) < 0.006 and abs(measured.half[0] - half[0]) < 0.0075
            label, _, pos, placed_yaw, *_ = mono._place(seg, cam, plane, Model(), np.zeros_like(whole), rgb)
            assert label == UNKNOWN and np.linalg.norm(pos[:2] - centre[:2]) < 0.006
            assert abs(mono.footprint_yaw(placed_yaw - turn - yaw)) < 0.2   # the grasp turns to within 0.35
            blind = measure(cam, mask, plane)
            assert blind.half[0] == blind.half[1]   # no image: its depth taken equal to its width
    grey = Segment(UNKNOWN, rough, int(rough.sum()), np.full(3, 0.8), 0.4)
    assert colour_mask(np.full_like(rgb, 190), grey) is rough   # pale on a pale table: the network's mask


def test_a_coloured_object_on_a_table_of_its_colour_keeps_the_networks_painting():
    """LIBERO's chocolate pudding on the living room's brown table: its colour's pixels are the
    table's too, so they bleed past the box all round (the fit to them 2.1 cm off, to the
    network's painting 0.8 cm); where what surrounds the segment is of its colour, the painting
    stands. The same box on a table of another colour is tightened to its own pixels."""
    from scipy import ndimage

    from perception.segmenter import Segment, colour_mask

    profile = load_profile("libero-openpi-living")
    cam, plane = profile.camera("base"), Plane(0.0, 0.0, profile.support_height)
    solid = Solid((0.04, 0.023, 0.0137))
    centre = np.array([-0.07, 0.08, plane.c + solid.half[2]])
    brown, darker = (95, 60, 35), (80, 50, 30)
    for table, tightened in ((brown, False), ((150, 150, 150), True), ((30, 60, 140), True)):
        rgb, whole = _painted_box(cam, centre, 0.1, solid, top=brown, front=darker, table=table)
        rough = ndimage.binary_dilation(whole, iterations=2)   # the network's painting, a little too wide
        seg = Segment("chocolate_pudding", rough, int(rough.sum()), np.median(rgb[whole], axis=0) / 255.0, 0.9)
        mask = colour_mask(rgb, seg)
        if tightened:
            assert np.count_nonzero(mask ^ whole) < 0.1 * whole.sum()
        else:
            assert mask is rough


def test_an_object_is_fitted_to_its_own_pixels_and_a_pale_one_on_a_pale_table_to_the_painting():
    """A labelled object of a colour is placed by its solid fitted to its own colour's pixels,
    where the network's rough painting (and the residual that painting leaves) is not used; so is
    a white one on a brown table, its shaded face included (a darker white, told from the table by
    its chromaticity); a pale one on a pale table is fitted to the painting and corrected by its
    label's residual."""
    from scipy import ndimage

    import perception.monocular as mono
    from perception.segmenter import Label, Segment

    cam = load_profile("reguide-sim").camera("base")
    solid = Solid((0.03, 0.03, 0.095), True)
    centre = np.array([0.1, -0.1, 0.095])
    red, whole = _painted_box(cam, centre, 0.0, solid, top=(110, 15, 30), front=(90, 12, 25))
    rough = ndimage.binary_dilation(whole, iterations=3) & ~ndimage.binary_erosion(whole, iterations=8)
    rough[:int(np.flatnonzero(whole.any(axis=1)).min()) + 4] = False   # the painting: too wide, its top cut

    class Model:
        labels = {"bottle": Label("bottle", "object", solid, (0.02, -0.02))}

    white, _ = _painted_box(cam, centre, 0.0, solid, top=(235, 235, 228), front=(135, 135, 130), table=(150, 100, 60))
    pale, _ = _painted_box(cam, centre, 0.0, solid, top=(205, 205, 205), front=(195, 195, 195), table=(190, 190, 185))
    for colour, image, residual_used in ((np.array([0.4, 0.05, 0.1]), red, False),
                                         (np.array([0.6, 0.6, 0.58]), white, False),
                                         (np.full(3, 0.78), pale, True)):
        seg = Segment("bottle", rough, int(rough.sum()), colour, 0.9, "bottle")
        label, _, pos, *_ = mono._place(seg, cam, Plane(0.0, 0.0, 0.0), Model(), np.zeros_like(whole), image)
        assert label == "bottle"
        if residual_used:
            plain = fit(cam, rough, solid, Plane(0.0, 0.0, 0.0))
            assert np.allclose(pos[:2], plain.pos[:2] + [0.02, -0.02])
        else:
            assert np.linalg.norm(pos[:2] - centre[:2]) < 0.004


def test_an_unknown_segment_shaped_like_the_guessed_type_is_placed_with_its_solid():
    """The network guessed a type it was not sure of (an unseen object that looks like none):
    the instance stays of no known type (a candidate for an unseen object), but its geometry is
    the guessed type's solid where that explains the segment better than a measured size."""
    import perception.monocular as mono
    from perception.segmenter import UNKNOWN, Label, Segment

    cam = load_profile("reguide-sim").camera("base")
    solid = Solid((0.035, 0.035, 0.1), True)
    centre = np.array([0.05, 0.02, 0.1])
    vv, uu = np.mgrid[0:224, 0:224]
    mask = silhouette(cam, centre, 0.0, solid, (uu.ravel() + 0.5, vv.ravel() + 0.5)).reshape(224, 224)

    class Model:
        labels = {"can": Label("can", "object", solid)}

    seg = Segment(UNKNOWN, mask, int(mask.sum()), np.full(3, 0.5), 0.4, "can")
    rgb = np.where(mask[..., None], 128, 0).astype(np.uint8)   # a grey can: no colour of its own to refine by
    label, kind, pos, _, placed_solid, iou, explained, *_ = mono._place(seg, cam, Plane(0.0, 0.0, 0.0), Model(),
                                                                        np.zeros_like(mask), rgb)
    assert (label, kind, explained, placed_solid) == (UNKNOWN, "object", False, solid)
    assert np.linalg.norm(pos[:2] - centre[:2]) < 0.005 and iou > 0.9
    label, *_, solid_measured, _, _, _, _ = mono._place(replace(seg, guess=UNKNOWN), cam, Plane(0.0, 0.0, 0.0),
                                                         Model(), np.zeros_like(mask), rgb)
    assert label == UNKNOWN and solid_measured != solid   # no guess: its own measured size


def test_two_touching_instances_of_a_label_are_split_and_one_is_not():
    """LIBERO-Spatial's two black bowls side by side are one component of the bowl label: a
    segment more than 1.6 instances large is fitted as one bowl and what it leaves as another,
    each placed where it stands; a single bowl's segment stays whole."""
    import perception.monocular as mono
    from perception.segmenter import Label, Segment

    cam = load_profile("reguide-sim").camera("base")
    solid = Solid((0.05, 0.05, 0.03), True)
    vv, uu = np.mgrid[0:224, 0:224]
    grid = (uu.ravel() + 0.5, vv.ravel() + 0.5)
    a, b = np.array([0.0, 0.0, 0.03]), np.array([0.095, 0.0, 0.03])
    masks = [silhouette(cam, c, 0.0, solid, grid).reshape(224, 224) for c in (a, b)]

    class Model:
        labels = {"bowl": Label("bowl", "object", solid)}

    plane, none = Plane(0.0, 0.0, 0.0), np.zeros((224, 224), bool)
    both = masks[0] | masks[1]
    parts = mono._split(Segment("bowl", both, int(both.sum()), np.full(3, 0.5), 0.9, "bowl"), cam, plane, Model(),
                        none)
    assert len(parts) == 2
    placed = sorted(fit(cam, p.mask, solid, plane, hidden=both & ~p.mask).pos[0] for p in parts)
    assert abs(placed[0] - a[0]) < 0.01 and abs(placed[1] - b[0]) < 0.01
    one = Segment("bowl", masks[0], int(masks[0].sum()), np.full(3, 0.5), 0.9, "bowl")
    assert mono._split(one, cam, plane, Model(), none) == [one]


class _Unsegmented(_Registration):
    """A resolution test's registration: its instances are given, and it keeps no segments, so
    nothing in it is a part of another (`Registration.parts`)."""

    def parts(self, f, among):
        return []


def test_a_spatial_phrase_takes_a_destination_the_segmenter_took_for_another_type(monkeypatch):
    """"the zone on the right" with one zone labelled and the other taken for a cereal box that
    the instruction does not name: the zone class explains the second as well, so both are
    candidates and the phrase picks the right one; without the spatial phrase the labelled one
    alone stands."""
    import perception.monocular as mono
    from perception.language import ParsedClause, Phrase

    def found(name, label, kind, x, iou):
        return mono.Found(name, label, kind, np.array([x, 0.0, 0.0]), 0.0, Solid((0.05, 0.05, 0.001)), iou, True,
                          np.ones(3), 100)

    left, right = found("zone_1", "zone", "fixture", -0.2, 0.9), found("cereal_box_1", "cereal_box", "object", 0.2,
                                                                      0.6)
    block = found("block_1", "block", "object", 0.0, 0.9)

    class Registration(_Unsegmented):
        def __init__(self):
            self.found = [left, right, block]

        def refit(self, f, label):
            return mono.replace(f, label=label, kind="fixture", iou=0.85) if f is right else None

    def clause(spatial):
        return ParsedClause(Phrase("the block", "block", "block"),
                            Phrase("the zone" + spatial, "zone", "zone", spatial=spatial.strip()), "push_toward")

    def rightmost(text, noun, candidates, landmarks):
        return max(candidates, key=lambda n: candidates[n][0])

    monkeypatch.setattr(mono, "pick", rightmost)
    (obj, dest), = mono.resolve((clause(" on the right"),), Registration(), "push the block into the zone on the right")
    assert (obj.name, dest.name, dest.label) == ("block_1", "cereal_box_1", "zone")
    (_, dest), = mono.resolve((clause(""),), Registration(), "push the block into the zone")
    assert dest.name == "zone_1"


def test_a_speck_fitted_as_a_type_whose_solid_it_mostly_hides_is_no_instance_of_it(sim_profile):
    """`Registration.refit` on the preset's camera: a can's own segment, fitted again as the can,
    stands for it where it lies; a 6 x 6 px speck of it, with the rest of the can's silhouette
    under another segment (as the hand, a nearer object or a carton's other printed panels lie
    in LIBERO's D cells), fits the can as well by the silhouette's overlap but covers under
    `MIN_COVER` of it, and stands for nothing (that speck won over the can's own segment)."""
    import perception.monocular as mono
    from perception.segmenter import Label, Segment
    from perception.silhouette import covered, silhouette_rows

    cam, plane = sim_profile.camera("base"), Plane(0.0, 0.0, sim_profile.support_height)
    can = Solid((0.033, 0.033, 0.05), True)
    pos = np.array([0.05, 0.0, plane.c + can.half[2]])
    rows, cols = np.arange(cam.height) + 0.5, np.arange(cam.width) + 0.5
    whole = silhouette_rows(cam, pos, 0.0, can, cols, rows)
    assert covered(cam, pos, 0.0, can, whole) == pytest.approx(1.0)
    v, u = (int(np.median(a)) for a in np.nonzero(whole))
    speck = np.zeros_like(whole)
    speck[v - 3:v + 3, u - 3:u + 3] = True
    assert covered(cam, pos, 0.0, can, speck) < mono.MIN_COVER

    class Model:
        labels = {"can": Label("can", "object", can)}

    reg = mono.Registration(cam, plane, Model(), np.zeros((cam.height, cam.width, 3), np.uint8))
    for name, mask in (("whole", whole), ("speck", speck)):
        reg.segments[name] = (Segment(mono.UNKNOWN, mask, int(mask.sum()), np.full(3, 0.5), 0.9), whole & ~mask)
        reg.found.append(mono.Found(name, mono.UNKNOWN, "object", pos, 0.0, can, 0.9, False, np.full(3, 0.5),
                                    int(mask.sum())))
    own = reg.refit(reg.found[0], "can")
    assert own is not None and np.linalg.norm(own.pos[:2] - pos[:2]) < 0.01
    assert fit(cam, speck, can, plane, hidden=whole & ~speck).iou > 0.9   # the overlap alone would take it
    assert reg.refit(reg.found[1], "can") is None


def test_segments_painted_inside_the_instructed_objects_silhouette_are_parts_of_it(sim_profile):
    """`resolve` on the preset's camera: a carton, one of its printed panels painted as a segment
    of another type (LIBERO's D4: the milk carton's panel labelled a wine bottle, on which S4 read
    the approach as committing to the wrong object), a box beside it and a basket. The carton is
    the instructed object; the panel, lying inside the carton's silhouette, is a part of it and
    leaves the scene; the box beside it, and the destination, stay."""
    import perception.monocular as mono
    from perception.language import ParsedClause, Phrase
    from perception.segmenter import Segment
    from perception.silhouette import silhouette_rows, within

    cam, plane = sim_profile.camera("base"), Plane(0.0, 0.0, sim_profile.support_height)
    rows, cols = np.arange(cam.height) + 0.5, np.arange(cam.width) + 0.5
    carton, box = Solid((0.03, 0.03, 0.07), False), Solid((0.03, 0.02, 0.03), False)
    where = {"milk-1": (carton, [0.05, 0.0]), "wine_bottle-1": (box, [0.05, 0.01]),
             "cracker-1": (box, [0.05, 0.12]), "basket-1": (Solid((0.08, 0.06, 0.04), False), [0.2, -0.1])}
    reg = mono.Registration(cam, plane, None, np.zeros((cam.height, cam.width, 3), np.uint8))
    drawn = {}
    for name, (solid, xy) in where.items():
        pos = np.array([*xy, plane.c + solid.half[2]])
        drawn[name] = silhouette_rows(cam, pos, 0.0, solid, cols, rows)
        reg.found.append(mono.Found(name, name.split("-")[0], "object", pos, 0.0, solid, 0.9, True, np.full(3, 0.5),
                                    int(drawn[name].sum())))
    panel = drawn["milk-1"].copy()
    panel[:int(np.median(np.nonzero(panel)[0]))] = False   # the carton's lower half, painted apart
    masks = {"milk-1": drawn["milk-1"] & ~panel, "wine_bottle-1": panel,
             "cracker-1": drawn["cracker-1"] & ~drawn["milk-1"], "basket-1": drawn["basket-1"]}
    for name, mask in masks.items():
        reg.segments[name] = (Segment(name.split("-")[0], mask, int(mask.sum()), np.full(3, 0.5), 0.9), ~mask)
    milk = reg.found[0]
    assert within(cam, milk.pos, 0.0, carton, panel) == pytest.approx(1.0)
    assert within(cam, milk.pos, 0.0, carton, masks["cracker-1"]) < mono.PART_OF
    clause = ParsedClause(Phrase("the milk", "milk", "milk"), Phrase("the basket", "basket", "basket"), "in")
    (obj, dest), = mono.resolve((clause,), reg, "put the milk in the basket")
    assert (obj.name, dest.name) == ("milk-1", "basket-1")
    assert [f.name for f in reg.found] == ["milk-1", "cracker-1", "basket-1"]


def test_the_registration_command_measures_a_cell_and_names_the_parts_it_left_out(sim_recording, tmp_path):
    """`reguide-sim registration` on C4's trial 1: the white bowl, on the pale table, is painted
    as several segments; the instructed one is registered within 3 cm of the simulator's bowl,
    and the others, inside its silhouette, are named as its parts in the results and the report."""
    import json

    from sim_clients.benchmark.registration import measure

    result = measure(sim_recording / "stats.json", None, "C4", 2, tmp_path)
    row = next(r for r in result["episodes"] if r["trial"] == 1)
    assert "failure" not in row and row["object_error_m"] < 0.03
    assert row["parts"] and row["object"] not in row["parts"]
    saved = json.loads((tmp_path / "registration.json").read_text())
    assert saved["episodes"][1]["parts"] == row["parts"]
    assert f"C4-1 ({', '.join(row['parts'])})" in (tmp_path / "report.md").read_text()


def test_a_movable_destination_is_an_object_of_the_destination_class():
    """LIBERO's plates, bowls and baskets are movable objects: "put the cream cheese in the bowl"
    takes the instance labelled as the bowl's type though it is no fixture, and where the
    instruction moves a bowl onto the plate, the bowl stays the object."""
    import perception.monocular as mono
    from perception.language import ParsedClause, Phrase

    def found(name, label, x):
        return mono.Found(name, label, "object", np.array([x, 0.0, 0.0]), 0.0, Solid((0.05, 0.05, 0.02)), 0.9, True,
                          np.ones(3), 100)

    class Registration(_Unsegmented):
        def __init__(self):
            self.found = [found("bowl-1", "bowl", -0.1), found("cheese-1", "cream_cheese", 0.1),
                          found("plate-1", "plate", 0.2)]

        def refit(self, f, label):
            return None

    def clause(obj, dest):
        return ParsedClause(Phrase(f"the {obj}", obj, obj), Phrase(f"the {dest}", dest, dest), "in")

    (obj, dest), = mono.resolve((clause("cream_cheese", "bowl"),), Registration(), "put the cream cheese in the bowl")
    assert (obj.name, dest.name) == ("cheese-1", "bowl-1")
    (obj, dest), = mono.resolve((clause("bowl", "plate"),), Registration(), "put the bowl on the plate")
    assert (obj.name, dest.name) == ("bowl-1", "plate-1")


def test_a_spatial_phrase_also_weighs_an_object_the_segmenter_did_not_label():
    """"the black bowl from table center" where the segmenter labelled the far bowl and not the
    one at the centre: the unlabelled one, fitted again as a bowl, is a candidate too, and the
    phrase picks it; without a spatial phrase the labelled bowl stands."""
    import perception.monocular as mono
    from perception.language import ParsedClause, Phrase

    def found(name, label, x, explained=True):
        return mono.Found(name, label, "object", np.array([x, 0.0, 0.0]), 0.0, Solid((0.05, 0.05, 0.02)), 0.9,
                          explained, np.ones(3), 100)

    class Registration(_Unsegmented):
        def __init__(self):
            self.found = [found("bowl-1", "bowl", 0.3), found("unknown-1", "unknown", 0.01, explained=False),
                          found("plate-1", "plate", -0.2)]

        def refit(self, f, label):
            return mono.replace(f, label=label, explained=True, iou=0.8) if f.name == "unknown-1" else None

    def clause(spatial):
        return ParsedClause(Phrase("the black bowl", "bowl", "bowl", spatial=spatial), Phrase("the plate", "plate",
                                                                                             "plate"), "on")

    text = "pick up the black bowl from table center and place it on the plate"
    (obj, _), = mono.resolve((clause("from table center"),), Registration(), text)
    assert obj.name == "unknown-1" and obj.label == "bowl"
    (obj, _), = mono.resolve((clause(""),), Registration(), "put the black bowl on the plate")
    assert obj.name == "bowl-1"


def test_a_pushed_object_moves_with_the_hand_in_contact_and_not_otherwise():
    """The pusher hides the pushed object from a base view in front of it: while the TCP touches
    its box and advances toward it, the estimate moves by the advance along the line to its
    centre; a hand away from it, above it, or drawing back leaves it."""
    from perception.track import PUSH_CONTACT, pushed_along

    pos, half = np.array([0.0, 0.1, 0.02]), np.array([0.02, 0.02, 0.02])
    behind = np.array([0.0, 0.07, 0.015])   # 1 cm from its front face, toward the camera
    moved = pushed_along(pos, half, behind, behind + [0.0, 0.03, 0.0])
    assert np.allclose(moved, [0.0, 0.13, 0.02])
    sideways = pushed_along(pos, half, behind, behind + [0.03, 0.03, 0.0])
    assert np.allclose(sideways[:2], [0.0, 0.13])          # the advance toward it, not the sideways motion
    assert pushed_along(pos, half, behind + [0, 0.03, 0], behind) is None        # drawing back
    far = behind - [0.0, PUSH_CONTACT + 0.01, 0.0]
    assert pushed_along(pos, half, far - [0, 0.01, 0], far) is None              # not in contact
    high = behind + [0.0, 0.0, 0.05]
    assert pushed_along(pos, half, high, high + [0.0, 0.03, 0.0]) is None        # above its top


def _tool(tcp, yaw: float = 0.0) -> np.ndarray:
    """A tool pose at `tcp`, turned by `yaw` about the vertical."""
    tool = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    tool[:2, :2], tool[:3, 3] = [[c, -s], [s, c]], tcp
    return tool


def test_a_fresh_view_moves_an_object_fitted_again_as_its_type_to_an_unlabelled_instance():
    """The resolution fitted an unlabelled segment again as the instruction's type (the pushed
    block); a later view finds it unlabelled again: the estimate moves to it (within the gate),
    also while the pushing hand is beside it, whereas an object the hand is over keeps its pose."""
    from perception.language import ParsedClause, Phrase
    from perception.monocular import Found
    from perception.segmenter import UNKNOWN
    from proxy.derive.stage import Scene

    def found(name, label, x, y):
        return Found(name, label, "object", np.array([x, y, 0.02]), 0.0, Solid((0.02, 0.02, 0.02)), 0.9,
                     label != UNKNOWN, np.ones(3), 100)

    push = ParsedClause(Phrase("the block", "block", "block"), Phrase("the zone", "zone", "zone"), "push_toward")
    scene = Scene([found("unknown_1", "block", 0.0, 0.1), found("jar_1", "jar", 0.2, 0.1)], (push,),
                  [("unknown_1", "zone_1/zone")])
    tcp = np.array([0.0, 0.07, 0.015])   # pushing it: beside its front face
    scene.update([found("unknown_1", UNKNOWN, 0.0, 0.13), found("jar_1", "jar", 0.2, 0.1)], _tool(tcp))
    assert np.allclose(scene.found["unknown_1"].pos[:2], [0.0, 0.13])
    over_jar = np.array([0.2, 0.1, 0.06])
    scene.update([found("jar_1", "jar", 0.23, 0.1)], _tool(over_jar))
    assert np.allclose(scene.found["jar_1"].pos[:2], [0.2, 0.1])


# -- the proxy with --client, end to end -------------------------------------------------------


@pytest.fixture(scope="module")
def derived_proxy(sim_recording):
    """The habitual diagnostic behind openpi's server, and a proxy that derives the side channel
    of clients that send none (``--client reguide-sim``, its shipped segmenter)."""
    from proxy.procs import start_proxy
    from sim_clients.backbones import serve

    with serve("habitual", 10).wait_healthy(60) as backbone, \
            start_proxy([backbone.url, backbone.url], extra=["--stats", str(sim_recording / "stats.json"),
                                                            "--client", "reguide-sim", "--grounding-workers",
                                                            "1"]) as proxy:
        yield proxy


def test_a_client_that_sends_no_side_channel_is_guided_end_to_end(derived_proxy):
    """`reguide-sim run --no-grounding` (openpi's keys, and the diagnostic's own state, which the
    proxy relays and never reads) on a Target Region cell: the proxy registers the scene from the
    agent view, parses the prompt (its spatial phrase picks one of two black bowls), guides the
    diagnostic to the instructed destination."""
    from sim_clients.episode import EpisodeConfig, run_episode

    record = run_episode(EpisodeConfig(server=derived_proxy.url, replan_steps=5, grounding=False, diagnostic=True),
                         get_cell("A1"), 0)
    infos = record["reguide"]
    assert record["grounding"] == "none" and all(i["side_keys"] == 0 for i in infos)
    assert infos[0]["boundary"] == "connection" and len({i["derived_episode"] for i in infos}) == 1
    assert "->stove-1/burner@" in infos[0]["derived"]
    assert any(i["mode"] == "transport" for i in infos), [i["cause"] for i in infos[:5]]
    assert record["success"], record["failure_stage"]


def test_a_bad_frame_or_prompt_passes_through_with_the_cause_and_no_other_session_notices(derived_proxy):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from sim_clients.episode import observation

    cell = get_cell("O2")
    env = TabletopEnv(cell.task.layout)
    env.reset(initial_state(cell, 1))
    good = observation(env, cell, "x", 10, grounding=False, diagnostic=True)
    a = WebsocketClientPolicy(derived_proxy.host, derived_proxy.port)
    b = WebsocketClientPolicy(derived_proxy.host, derived_proxy.port)
    first = a.infer(good)["reguide"]
    assert first["mode"] != "passthrough" and first["derived_episode"].endswith("-e1")
    broken = a.infer(good | {"observation/state": np.zeros(3)})["reguide"]   # a wrong frame mid-episode
    assert broken["mode"] == "passthrough" and "observation/state holds 3" in broken["cause"]
    assert b.infer(good | {"prompt": "sing a song"})["reguide"]["cause"].startswith("no derived guidance: ")
    again = a.infer(good)["reguide"]
    assert again["mode"] != "passthrough" and again["derived_episode"] == first["derived_episode"]


def test_a_detector_that_cannot_load_refuses_the_proxy_at_start(sim_recording, tmp_path):
    from proxy.cli import main

    (tmp_path / "segmenter.json").write_text("{}")
    argv = ["serve", "--upstream", "ws://127.0.0.1:9", "--stats", str(sim_recording / "stats.json"), "--client",
            "reguide-sim", "--detector", f"fitted:{tmp_path}"]
    assert main(argv) == 2
    assert main(argv[:-2] + ["--client", str(tmp_path / "no-such-profile.json")]) == 2


def test_a_demonstration_frame_is_replayed_with_every_box_where_it_was_recorded(sim_recording):
    """The segmenter's frames are labelled by the recorded boxes, so the replayed scene must
    show every entity there: `entity_pos` is its box's centre, not its body's origin (an object
    placed by its origin stood half its height above the table, and the segmenter learned to
    paint objects below themselves)."""
    from sim_clients.appearance import _pose
    from sim_clients.env import TabletopEnv
    from sim_clients.tasks import get_task
    from stats.readers import read

    demo = read(sim_recording / "demos.hdf5")[0]
    env = TabletopEnv(get_task(demo.task).layout)
    for t in (0, len(demo.time) // 2):
        _pose(env, demo, t)
        for i, e in enumerate(demo.entities):
            assert np.allclose(env.box(e.name)[0], demo.entity_pos[t, i], atol=1e-6), (e.name, t)


def test_the_segmenter_is_fitted_from_the_recorded_demonstrations_and_loads_back(sim_recording, tmp_path):
    """`reguide-sim fit-detector` on the demonstrations file alone (a tiny fit: the pipeline, not
    its accuracy, which docs/results/derived-grounding reports): every object and fixture type is a
    label with its declared solid, and the folder loads as the proxy loads it."""
    from perception.segmenter import Segmenter
    from sim_clients.appearance import fit_detector

    summary = fit_detector(sim_recording / "demos.hdf5", tmp_path / "seg", load_profile("reguide-sim"), per_task=1,
                           per_demo=2, epochs=1)
    model = Segmenter.load(tmp_path / "seg")
    assert summary["frames"] == 2 * 13 and set(model.labels) == set(summary["labels"]) >= {"bowl", "plate", "basket"}
    assert model.labels["plate"].kind == "fixture" and model.labels["bowl"].solid.round_
    assert model.probabilities(np.zeros((224, 224, 3), np.uint8)).shape == (len(model.names), 224, 224)


def test_frames_files_join_their_labels_and_fit_through_the_proxy_command(sim_recording, tmp_path, capsys):
    """`reguide-proxy fit-detector` on frames files written elsewhere (LIBERO's environment writes
    them, `reguide-libero frames`): two files of different label sets are joined, each pixel keeps
    the label it was painted with, the fit loads back with every label; a file that lacks a field
    is refused with the field named."""
    from perception.segmenter import Segmenter
    from proxy.cli import main as proxy_main
    from proxy.derive.fitting import declared, read_all, read_frames, write_frames
    from sim_clients.appearance import frames
    from stats.readers import read

    profile = load_profile("reguide-sim")
    demos = read(sim_recording / "demos.hdf5")
    by_task = {}
    for d in demos:
        by_task.setdefault(d.task, d)
    parts = [list(by_task.values())[:2], list(by_task.values())[2:4]]
    paths, written = [], []
    for i, part in enumerate(parts):
        labels = declared(part)
        fs = list(frames(part, profile, labels, per_demo=2))
        paths.append(tmp_path / f"f{i}.npz")
        write_frames(paths[-1], fs, labels)
        written.append((fs, labels))
    back, _ = read_frames(paths[0])
    assert np.array_equal(back[0].labels, written[0][0][0].labels)
    assert back[0].truth is not None and back[1].truth is None
    joined, labels, _ = read_all(paths)
    names = Segmenter.label_names(labels)
    assert {x.name for x in labels} == {x.name for _, ls in written for x in ls}
    k = 0
    for fs, ls in written:
        own = Segmenter.label_names(ls)
        for f in fs:
            painted = f.labels >= 0
            assert painted.any() and (f.labels > 1).any()
            assert [own[i] for i in f.labels[painted]] == [names[i] for i in joined[k].labels[painted]]
            k += 1
    assert proxy_main(["fit-detector", *map(str, paths), "--out", str(tmp_path / "seg"), "--epochs", "1"]) == 0
    assert set(Segmenter.load(tmp_path / "seg").labels) == {x.name for x in labels}
    with np.load(paths[0]) as data:
        np.savez(tmp_path / "bad.npz", **{k: data[k] for k in data if k != "support"})
    assert proxy_main(["fit-detector", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "seg2")]) == 2
    assert "support" in capsys.readouterr().err


def test_the_latency_bench_sends_a_cell_observation_through_a_deriving_proxy_beside_a_plain_one(sim_recording,
                                                                                               tmp_path):
    """`reguide-proxy bench --observation` (written by `reguide-sim observation`) with
    `--proxy-args`: every reply of the deriving proxy is guided from the side channel it derived,
    a plain proxy is measured in the same run, and a file that is no observation is refused."""
    from proxy.bench import BenchConfig, run
    from sim_clients.cli import main as sim_main

    path = tmp_path / "a1.msgpack"
    assert sim_main(["observation", "--cell", "A1", "--out", str(path)]) in (0, None)
    report = run(BenchConfig(requests=12, warmup=2, calibrate=False, observation=path,
                             proxy_args=("--stats", str(sim_recording / "stats.json"), "--client", "reguide-sim")))
    assert report["derived"] == 12   # (its actions may differ from the direct ones: it guides)
    assert report["plain_proxy"]["action_mismatches"] == 0 and report["plain_proxy"]["added_ms"]["p50"] > -10
    (tmp_path / "bad.msgpack").write_text("no")
    with pytest.raises(ConfigError, match="bad.msgpack"):
        run(BenchConfig(requests=12, observation=tmp_path / "bad.msgpack"))


def test_a_grasp_that_missed_is_let_go_once_the_hand_has_lifted():
    """The derivation takes an object for held once the fingers close at it; once the hand has
    lifted past the lift check, one fresh registration asked for then still finding it where it
    rested says the grasp missed (the fingers closed over it): the hand holds nothing and the
    object stays where it was seen. An object that left with the hand is seen elsewhere, and stays
    held."""
    import perception.monocular as mono
    from proxy.derive.stage import MISSED, Scene

    def found(x: float) -> mono.Found:
        return mono.Found("can-1", "can", "object", np.array([x, 0.0, 0.05]), 0.0, Solid((0.033, 0.033, 0.05), True),
                          0.9, True, np.full(3, 0.5), 400)

    for seen_at, missed in ((0.005, True), (0.09, False)):
        scene = Scene([found(0.0)], (), [])
        tool = np.eye(4)
        for z, opening in ((0.07, 0.08), (0.06, 0.08), (0.06, 0.03)):   # down to it, open, then closed
            tool[:3, 3] = (0.0, 0.0, z)
            scene.carry(tool, opening)
            # near it, then closed on it but not lifted: views, one at a time (re-anchoring the offset: a test of
            # their own)
            assert scene.wants_view(tool[:3, 3])
        assert scene.hold is not None and scene.hold.name == "can-1"
        tool[:3, 3] = (0.0, 0.0, 0.09)   # lifted a little: not yet
        scene.carry(tool, 0.03)
        assert not scene.wants_view(tool[:3, 3])
        tool[:3, 3] = (0.0, 0.0, 0.15)   # lifted past the check: one view, asked for once
        scene.carry(tool, 0.03)
        assert scene.wants_view(tool[:3, 3]) and not scene.wants_view(tool[:3, 3])
        scene.update([found(seen_at)], tool.copy())
        assert (scene.hold is None) == missed
        if missed:
            assert abs(scene.found["can-1"].pos[0] - seen_at) < 1e-9 and seen_at <= MISSED
        else:   # still held: it moves with the hand
            scene.carry(tool, 0.03)
            assert scene.found["can-1"].pos[2] > 0.1


def test_a_held_object_that_still_rests_takes_its_offset_in_the_hand_from_a_fresh_view():
    """A rim grasp drags the bowl while the fingers close: the derivation took it for held at its
    old rest, so a view while the hand has not lifted it yet (within RESTING of the grasp height)
    re-anchors the offset, and the lifted bowl is carried where it truly hangs. A view of the hand
    lifted past RESTING, or one that finds no bowl within the gate, leaves the offset as it was."""
    import perception.monocular as mono
    from perception.refine import GATES
    from proxy.derive.stage import RESTING, Scene

    def bowl(x: float) -> mono.Found:
        return mono.Found("bowl-1", "bowl", "object", np.array([x, 0.0, 0.024]), 0.0, Solid((0.059, 0.059, 0.024)),
                          0.9, True, np.full(3, 0.1), 900)

    scene = Scene([bowl(0.0)], (), [])
    rim = np.array([0.087, 0.0, 0.005])   # at the far rim
    for opening in (0.08, 0.08, 0.03):
        scene.carry(_tool(rim, 0.3), opening)
    assert scene.hold is not None and scene.resting(rim) and scene.wants_view(rim)
    scene.update([bowl(0.025)], _tool(rim, 0.3))   # the view: dragged 2.5 cm toward the hand
    assert np.allclose(scene.found["bowl-1"].pos[:2], [0.025, 0.0]) and np.allclose(scene.hold.rest[:2], [0.025, 0.0])
    up = rim + [0.0, 0.0, 0.15]
    scene.carry(_tool(up, 0.3), 0.03)   # its wall in the fingers: the view's bowl drawn the last 3 mm in
    assert np.allclose(scene.found["bowl-1"].pos, [0.087 - 0.059, 0.0, 0.174])
    lifted = rim + [0.0, 0.0, RESTING + 0.005]
    assert not scene.resting(up) and not scene.resting(lifted)
    offset = scene.hold.offset.copy()
    scene.update([bowl(0.05)], _tool(lifted, 0.3))             # the hand had lifted it: not re-anchored
    scene.update([bowl(0.025 + GATES["object"] + 0.01)], _tool(rim, 0.3))   # resting, but none in the gate
    assert np.allclose(scene.hold.offset, offset)


def test_an_object_fitted_again_as_its_type_keeps_its_own_height_where_an_unlabelled_instance_moves_it():
    """LIBERO's D4: the milk carton (13 cm tall) was fitted again as the milk at the first
    registration; a later view finds it unlabelled, with a solid measured from its segment 5 mm
    tall. The carton moves to where that instance stands, its foot on the table and its centre at
    its own height: at rest, while the hand rests on it (its offset in the hand taken anew), and
    carried. Its centre taken at the measured solid's height sank its box into the table, so the
    hand holding it was never at it for the guidance."""
    from perception.monocular import Found
    from perception.segmenter import UNKNOWN
    from proxy.derive.stage import Scene

    table, carton, speck = 0.9, Solid((0.026, 0.027, 0.066)), Solid((0.02, 0.02, 0.0025))

    def milk(x: float, label: str = "milk", solid: Solid = carton) -> Found:
        return Found("unknown-5", label, "object", np.array([x, 0.25, table + solid.half[2]]), 0.0, solid, 0.9,
                     label != UNKNOWN, np.ones(3), 300)

    scene = Scene([milk(0.0)], (), [])
    away = np.array([0.0, 0.05, table + 0.3])
    scene.update([milk(0.01, UNKNOWN, speck)], _tool(away))   # at rest, the hand away
    assert np.allclose(scene.found["unknown-5"].pos, [0.01, 0.25, table + carton.half[2]])
    grasp = np.array([0.01, 0.25, table + 0.07])
    for opening in (0.08, 0.08, 0.05):
        scene.carry(_tool(grasp), opening)
    assert scene.hold is not None and scene.resting(grasp)
    scene.update([milk(0.015, UNKNOWN, speck)], _tool(grasp))   # the fingers closing drag it 5 mm
    assert np.allclose(scene.hold.offset, [0.005, 0.0, carton.half[2] - 0.07])
    scene.carry(_tool(grasp + [0.1, -0.1, 0.1]), 0.05)
    assert np.allclose(scene.found["unknown-5"].pos, [0.115, 0.15, table + carton.half[2] + 0.1])


def test_a_close_within_reach_of_two_objects_holds_the_instructed_one_until_the_lift_check_says_otherwise():
    """The fingers close at a bowl's rim beside a box, the TCP within both grasp boxes: the
    derivation takes the instructed bowl for held (taking the box would read as a wrong binding
    while the policy carries the bowl). Once the hand has lifted, the lift check's view decides: a
    bowl seen where it rested while the box is not says the hand holds the box, at its offset in
    the hand from the grasp; both still where they rested says it holds nothing."""
    from perception.language import ParsedClause, Phrase
    from perception.monocular import Found
    from proxy.derive.stage import Scene

    def found(name, label, x, half):
        return Found(name, label, "object", np.array([x, 0.0, half[2]]), 0.0, Solid(half), 0.9, True, np.ones(3), 400)

    bowl, box = (0.059, 0.059, 0.024), (0.035, 0.02, 0.025)
    put = ParsedClause(Phrase("the bowl", "bowl", "bowl"), Phrase("the drawer", "drawer", "drawer"), "in")
    rim = np.array([0.084, 0.0, 0.005])   # 2.5 cm past the bowl's footprint, 2.4 cm short of the box's
    for box_left in (False, True):
        scene = Scene([found("box-1", "cheese_box", 0.143, box), found("bowl-1", "bowl", 0.0, bowl)], (put,),
                      [("bowl-1", "drawer-1")])
        for opening in (0.06, 0.06, 0.04):   # the box's grasp box first, the bowl's too, then the close
            scene.carry(_tool(rim), opening)
        assert scene.hold is not None and scene.hold.name == "bowl-1" and scene.hold.beside == ("box-1",)
        up = rim + [0.0, 0.0, 0.12]
        scene.carry(_tool(up), 0.04)
        assert scene.wants_view(up)
        seen = [found("bowl-1", "bowl", 0.0, bowl)] + ([] if box_left else [found("box-1", "cheese_box", 0.143, box)])
        scene.update(seen, _tool(up))
        if box_left:   # the box left with the hand: held at its offset from the grasp, its side in the fingers
            assert scene.hold is not None and scene.hold.name == "box-1"
            scene.carry(_tool(up), 0.04)
            assert np.allclose(scene.found["box-1"].pos, [0.084 + 0.035, 0.0, 0.145])
        else:
            assert scene.hold is None
        assert np.allclose(scene.found["bowl-1"].pos[:2], [0.0, 0.0])


def test_an_instructed_object_near_a_close_in_another_objects_grasp_box_is_held_drawn_into_the_fingers():
    """v10 on A3 closes on the bowl's rim while dragging it 3 cm toward the hand, and the views
    lag: at the close the bowl's estimate is 2.4 cm behind it, the TCP outside its grasp box but
    inside the cheese box's beside it. The derivation holds the instructed bowl, near the hand
    (the lift check decides), drawn in until the TCP is on its side: where the closed fingers
    hold it. A box whose footprint holds the TCP keeps its offset; a box is drawn in across its
    turned sides."""
    from perception.language import ParsedClause, Phrase
    from perception.monocular import Found
    from proxy.derive.stage import Scene, _drawn_in

    def found(name, label, x, half, round_=False, yaw=0.0):
        return Found(name, label, "object", np.array([x, 0.0, half[2]]), yaw, Solid(half, round_), 0.9, True,
                     np.ones(3), 400)

    bowl, box = (0.058, 0.059, 0.0245), (0.03, 0.022, 0.016)
    put = ParsedClause(Phrase("the bowl", "bowl", "bowl"), Phrase("the drawer", "drawer", "drawer"), "in")
    tcp = np.array([0.048, 0.0, 0.001])   # 9.6 cm from the lagging estimate: out of its grasp box (8.9 cm)
    scene = Scene([found("bowl-1", "bowl", -0.048, bowl, True), found("box-1", "cheese_box", 0.104, box)], (put,),
                  [("bowl-1", "drawer-1")])
    for opening in (0.07, 0.07, 0.05):
        scene.carry(_tool(tcp), opening)
    assert scene.hold is not None and scene.hold.name == "bowl-1" and scene.hold.beside == ("box-1",)
    scene.carry(_tool(tcp + [0.0, 0.0, 0.1]), 0.05)
    assert np.allclose(scene.found["bowl-1"].pos, [0.048 - 0.059, 0.0, 0.1245])   # its rim at the TCP
    # had the lift check found the bowl where it rested and the box gone, the hand would hold the box, at its offset
    # from the last view that placed it while the fingers closed, drawn in
    scene = Scene([found("bowl-1", "bowl", -0.048, bowl, True), found("box-1", "cheese_box", 0.104, box)], (put,),
                  [("bowl-1", "drawer-1")])
    for opening in (0.07, 0.07, 0.05):
        scene.carry(_tool(tcp), opening)
    closing = tcp + [0.005, 0.0, 0.0]
    assert scene.resting(closing)
    dragged = found("box-1", "cheese_box", 0.075, box)   # the closing fingers drag it in, the TCP over it
    scene.update([found("bowl-1", "bowl", -0.048, bowl, True), dragged], _tool(closing))
    assert np.allclose(scene.found["box-1"].pos[:2], [0.075, 0.0])   # under the hand, yet placed: it may be held
    up = tcp + [0.0, 0.0, 0.12]
    scene.carry(_tool(up), 0.05)
    assert scene.wants_view(up)
    scene.update([found("bowl-1", "bowl", -0.048, bowl, True)], _tool(up))
    assert scene.hold is not None and scene.hold.name == "box-1"
    scene.carry(_tool(up), 0.05)
    assert np.allclose(scene.found["box-1"].pos[:2], [up[0] + 0.075 - closing[0], 0.0])   # not from the grasp's tool
    # the same close with no instructed object near: the box's, not drawn (the TCP is over its footprint)
    scene = Scene([found("bowl-1", "bowl", -0.2, bowl, True), found("box-1", "cheese_box", 0.06, box)], (put,),
                  [("bowl-1", "drawer-1")])
    for opening in (0.07, 0.07, 0.05):
        scene.carry(_tool(tcp), opening)
    assert scene.hold is not None and scene.hold.name == "box-1" and scene.hold.beside == ()
    assert np.allclose(scene.hold.offset, [0.012, 0.0, 0.015])
    turned = found("box-1", "cheese_box", 0.0, box, yaw=math.pi / 2)   # its 2.2 cm half-width along x
    assert np.allclose(_drawn_in(turned, np.array([0.05, 0.01, 0.0])), [0.028, 0.0, 0.016])


def test_a_view_near_the_hand_registers_only_the_segments_there_and_places_them_as_the_whole_one():
    """The views the derivation takes while the hand is near an object register only the
    segments within NEAR of the TCP's foot (for the lift check also of where the held object
    rested): the same instances at the same poses, in a third of the time, so that they come
    back while the hand is about where they were taken. After the hand lets go, the whole image."""
    from perception.monocular import register_image, touches
    from perception.segment import Plane
    from perception.segmenter import Segmenter
    from perception.track import NEAR
    from proxy.derive.profile import load_profile, segmenter_folder
    from proxy.derive.stage import Scene
    from sim_clients.cells import get_cell, initial_state
    from sim_clients.env import TabletopEnv

    profile = load_profile("reguide-sim")
    camera, plane = profile.camera("base"), Plane(0.0, 0.0, profile.support_height)
    model = Segmenter.load(segmenter_folder(None, "reguide-sim"))
    cell = get_cell("A3")
    env = TabletopEnv(cell.task.layout)
    env.reset(initial_state(cell, 0))
    rgb = env.render("agentview")
    whole = register_image(rgb, camera, plane, model)
    bowl = next(f for f in whole.found if f.label == "bowl")
    foot = np.r_[bowl.pos[:2] + [0.1, 0.0], profile.support_height]   # the TCP beside the bowl's rim
    local = register_image(rgb, camera, plane, model, around=(foot[None], NEAR))
    assert {f.label for f in local.found} < {f.label for f in whole.found} and "bowl" in {f.label for f in local.found}
    for f in local.found:
        g = next(g for g in whole.found if g.label == f.label and np.allclose(g.pos, f.pos))
        assert f.solid == g.solid and f.iou == g.iou
    far = [f for f in whole.found if f.label not in {g.label for g in local.found}]
    assert far and not any(touches(whole.segments[f.name][0].mask, camera, (foot[None], NEAR)) for f in far)

    scene = Scene(list(whole.found), (), [])
    tcp = np.r_[foot[:2], 0.2]
    points, radius = scene.around(tcp, plane)
    assert radius == NEAR and np.allclose(points, [foot])
    scene.checking = bowl.pos.copy()   # the lift check: also where the held object rested
    points, _ = scene.around(tcp, plane)
    assert np.allclose(points, [foot, np.r_[bowl.pos[:2], profile.support_height]])
    scene.look = True   # the hand let go
    assert scene.around(tcp, plane) is None


def test_a_fixture_known_only_as_a_spot_on_the_table_leaves_the_derived_scene_unless_a_clause_names_it():
    """LIBERO's living room trains "put the chocolate pudding to the right of the plate", whose
    destination is an area of the table itself (`living_room_table/plate_right_region`: the
    statistics hold no shape for it). The segmenter paints that spot where the demonstrations
    had it, 10 cm beside the plate, in every first state; kept, it is the pudding's habitual
    destination (S1), and the carry to the plate passing it read as dwelling there (S5: a
    transport in the instructed B2, where the oracle side channel sends no such area). The
    derived side channel leaves it out, and keeps an instance so labelled that a clause names."""
    from concurrent.futures import Future

    from perception.monocular import Found
    from proxy.derive.stage import Derivation, Waiting
    from stats.schema import load

    stats = load("docs/results/derived-grounding/libero-scripted/stats.json")
    assert stats.fixtures["living_room_table"].shape is None and stats.fixtures["flat_stove"].shape is not None
    profile = load_profile("libero-openpi-living")
    key = profile.cameras["base"].key

    def found(name, label, kind, x):
        return Found(name, label, kind, np.array([x, 0.1, 0.45]), 0.0, Solid((0.05, 0.05, 0.007)), 0.9, True,
                     np.ones(3), 900)

    class Workers:   # the worker pool's answer, at once
        def __init__(self, pairs):
            self.pairs = pairs

        def ground(self, *args):
            future = Future()
            future.set_result(([found("plate-1", "plate", "object", 0.13), found("chocolate_pudding-1",
                                "chocolate_pudding", "object", -0.05), found("living_room_table-1",
                                "living_room_table", "fixture", 0.15)], self.pairs))
            return future

    def entities(pairs, prompt):
        d = Derivation(profile, stats, vocabulary(stats), Workers(pairs), 0, 5)
        step = d.observe({profile.prompt: prompt, profile.state.key: np.r_[-0.06, 0.0, 0.68, np.pi, 0.0, 0.0,
                                                                             0.04, -0.04],
                          key: np.zeros((224, 224, 3), np.uint8)})
        assert isinstance(step, Waiting)
        return step.then(step.future.result()).side.entities

    kept = entities([("chocolate_pudding-1", "plate-1")], "put the chocolate pudding on the plate")
    assert set(kept) == {"plate-1", "chocolate_pudding-1"}
    assert kept["chocolate_pudding-1"].half_turn   # a silhouette shows no box's front (G1, `Entity.half_turn`)
    named = entities([("chocolate_pudding-1", "living_room_table-1")], "put the chocolate pudding on the plate")
    assert "living_room_table-1" in named and not named["living_room_table-1"].half_turn
