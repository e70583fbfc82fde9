"""The LIBERO cells, client and dataset reader, in LIBERO's own simulator (make test-libero).

They run in LIBERO's environment; the proxy and the policy server run from the project's own
(REGUIDE_MAIN_PYTHON), as a user runs them."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from proxy.procs import start_proxy, start_reference_upstream
from sim_clients.libero import cells as C
from sim_clients.libero.world import IDLE, LiberoWorld

MAIN_PYTHON = os.environ.get("REGUIDE_MAIN_PYTHON", sys.executable)


@pytest.mark.parametrize("name", list(C.CELLS))
def test_every_cell_parses_and_validates_on_its_first_two_states(name):
    """LIBERO's own tasks (O1-O10) are checked at rest and with the goal false at the start; the
    placement check is the cells' (O4's rack takes a bottle lying in its slot, not put upright)."""
    cell = C.CELLS[name]
    if not cell.original:   # the stored file is what the cell's edit writes
        assert C.bddl_path(cell).read_text() == C.write_bddl(C.cell_problem(cell), cell.instruction)
    problem = C.parse(C.bddl_path(cell))
    assert " ".join(problem["language_instruction"]).lower() == cell.instruction.lower() or cell.original
    stored, seeds = C.initial_states(cell)
    assert len(stored) >= C.TRIALS
    world = LiberoWorld(C.bddl_path(cell), cameras=False)
    try:
        for k in range(2):
            assert C.validate(world, stored[k], int(seeds[k]), placed=not cell.original) == [], (name, k)
    finally:
        world.close()


def test_a_bad_state_fails_validation():
    """The validation can fail: the anchor's own state is rejected where its goal already holds."""
    cell = C.CELLS["B3"]   # cream cheese on the plate
    world = LiberoWorld(C.bddl_path(cell), cameras=False)
    try:
        world.reset(C.initial_states(cell)[0][0], 0)
        world.put("cream_cheese_1", "plate_1")
        for _ in range(40):
            world.step(IDLE)
        assert world.success()
        problems = C.validate(world, world.state(), 0)
        assert any("already holds" in p for p in problems)
    finally:
        world.close()


@pytest.mark.parametrize("name", ["O3", "A2", "C1", "D3"])
def test_side_channel_entities_match_the_simulator(name):
    cell = C.CELLS[name]
    world = LiberoWorld(C.bddl_path(cell), cameras=False)
    try:
        world.reset(C.initial_states(cell)[0][0], 0)
        side = world.side_channel(f"{name}-0", 0)
        entities = {e["name"]: e for e in side["reguide/entities"]}
        problem = C.parse(C.bddl_path(cell))
        declared = {n for group in ("objects", "fixtures") for names in problem[group].values() for n in names}
        bodies = {n for n in declared if n in world.inner.obj_body_id}
        assert {n for n, e in entities.items() if e["kind"] != "region"} == bodies
        for n in bodies:
            e = entities[n]
            body = world.data.xpos[world.inner.obj_body_id[n]]
            # the body's origin lies in (or at the skin of) its box, and the box is its geoms'
            assert np.all(np.abs(body[:2] - e["pos"][:2]) <= e["half_extents"][:2] + 1e-3), n
            assert e["joint"] == ("none" if n in world.fixtures else "free")
        for r, e in entities.items():
            if e["kind"] == "region":
                parent, local = r.split("/", 1)
                site = world.model.site(f"{parent}_{local}")
                assert np.allclose(e["pos"], world.data.site_xpos[site.id])
        for clause in side["reguide/task"]["clauses"]:
            assert clause["object"] in entities and clause["destination"] in entities
    finally:
        world.close()


def test_libero_layout_file_round_trips_through_the_replay_reader(tmp_path):
    import h5py

    from sim_clients.libero.record import record
    from stats.readers import read

    path = tmp_path / "put_the_wine_bottle_on_the_rack_demo.hdf5"
    truth = record(C.CELLS["O4"], 1, path)
    assert truth, "the expert did not complete the task from the first stored states"
    with h5py.File(path) as f:   # LIBERO's layout: no object poses in the file
        g = f["data/demo_0"]
        assert {"actions", "states", "robot_states", "obs"} <= set(g) and "entity_pos" not in g["obs"]
    demos = read(path)
    assert [d.id for d in demos] == sorted(truth)
    for d in demos:
        for name, centres in truth[d.id].items():
            err = np.abs(d.entity_pos[:, d.index(name)] - centres).max()
            assert err < 1e-3, (name, err)
        moved = np.linalg.norm(d.entity_pos[-1, d.index("wine_bottle_1")] - d.entity_pos[0, d.index("wine_bottle_1")])
        assert moved > 0.1   # the demonstration carried the bottle
        assert d.clauses[0].object == "wine_bottle_1" and d.clauses[0].destination == "wine_rack_1"


def test_a_two_clause_task_is_recorded_in_order_and_its_table_region_read_as_a_destination(tmp_path):
    """O5 (LIBERO-10): the white mug onto the plate, then the pudding into a region of the host
    table, which has no entity of its own: the reader makes the region one."""
    from sim_clients.libero.record import record
    from stats.mine import mine
    from stats.readers import read

    path = tmp_path / "o5_demo.hdf5"
    assert record(C.CELLS["O5"], 1, path), "the expert did not complete both placements"
    (demo,) = read(path)
    mug, pudding = demo.clauses
    assert (mug.object, mug.destination) == ("porcelain_mug_1", "plate_1")
    assert (pudding.object, pudding.destination) == ("chocolate_pudding_1", "living_room_table/plate_right_region")
    assert pudding.region is None and demo.entity(pudding.destination).kind == "fixture"
    for clause in demo.clauses:   # each object ended within its destination's area
        end = demo.entity_pos[-1, demo.index(clause.object)][:2]
        area = demo.entity_pos[0, demo.index(clause.destination)][:2]
        assert np.all(np.abs(end - area) <= demo.entity(clause.destination).half_extents[:2] + 0.01)
    assert {"plate", "living_room_table"} <= set(mine([demo])["classes"])   # both destinations have statistics


def test_cells_are_selected_by_names_and_groups_in_order():
    assert [c.name for c in C.select("O2, A, B1")] == ["O2", "A1", "A2", "A3", "A4", "B1"]
    assert [c.name for c in C.select("A1,A")] == ["A1", "A2", "A3", "A4"]   # each once
    assert len(C.select("all")) == 26 and all(c.original for c in C.select("orig"))
    with pytest.raises(ValueError, match="'E'"):
        C.select("A1,E")


def test_a_file_of_another_problem_is_refused(tmp_path):
    import h5py

    from stats.errors import StatsInputError
    from stats.readers import read

    path = tmp_path / "bad.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["bddl_file_name"] = str(C.bddl_path(C.CELLS["O4"]))
        data.attrs["problem_info"] = '{"language_instruction": "put the wine bottle on the rack"}'
        g = data.create_group("demo_0")
        g.create_dataset("states", data=np.zeros((5, 12)))
        g.create_dataset("actions", data=np.zeros((5, 7)))
    with pytest.raises(StatsInputError, match="not of this BDDL problem"):
        read(path)


def test_client_runs_an_episode_through_the_proxy_to_a_real_openpi_server(tmp_path):
    """The reference policy (openpi's own server) refuses any observation that carries
    reguide/* keys, so a completed episode also shows that the proxy stripped them."""
    from sim_clients.libero.client import BenchConfig, bench

    cfg = BenchConfig(cells=[C.CELLS["A4"]], trials=1, max_steps=15, out=tmp_path)
    with start_reference_upstream(python=MAIN_PYTHON) as up, start_proxy([up.url], python=MAIN_PYTHON) as px:
        results = bench(cfg, {"bare": (up.url, False), "reguide": (px.url, True)})
    for method in ("bare", "reguide"):
        (episode,) = results["methods"][method]["A4"]["episodes"]
        assert episode["steps"] == 15 and episode["queries"] == 3
    assert results["methods"]["reguide"]["A4"]["episodes"][0]["timeline"] == ["passthrough"] * 3  # no statistics
    assert (tmp_path / "report.md").read_text().startswith("# Paired compositional benchmark")
    again = bench(cfg, {"bare": ("ws://127.0.0.1:9", False), "reguide": ("ws://127.0.0.1:9", True)})  # nothing left
    assert again["resumed"] == 2 and again["methods"]["reguide"]["A4"]["episodes"][0]["steps"] == 15


def test_the_habitual_view_reaches_a_table_region_the_cell_goal_does_not_send():
    """B1's habitual goal is LR6's two placements; the second's table region is not in B1's
    goal, so the side channel leaves it out, but the scripted policy is sent its box."""
    from sim_clients.libero.client import scripted_view

    cell = C.CELLS["B1"]
    world = LiberoWorld(C.bddl_path(cell), cameras=False)
    try:
        world.reset(C.initial_states(cell)[0][0], int(C.initial_states(cell)[1][0]))
        sent = {e["name"] for e in world.side_channel("B1-0", 0)["reguide/entities"]}
        assert "living_room_table/plate_right_region" not in sent
        view = scripted_view(world, cell, "B1-0", "habitual", 10)
        assert len(view["clauses"]) == 2 and not any(c["holds"] for c in view["clauses"])
        region = world.data.site_xpos[world.model.site("living_room_table_plate_right_region").id]
        assert np.allclose(view["clauses"][1]["destination"][0], region)
    finally:
        world.close()


def test_the_habitual_goal_is_the_anchor_task_in_the_cell_scene():
    assert C.habitual_goal(C.CELLS["A1"]) == [("on", "akita_black_bowl_1", "plate_1")]
    assert C.habitual_goal(C.CELLS["B1"])[0] == ("on", "moka_pot_1", "plate_1")   # in the white mug's place
    assert C.habitual_goal(C.CELLS["B3"]) == [("on", "akita_black_bowl_1", "plate_1")]
    assert C.habitual_goal(C.CELLS["C1"]) == [("in", "macaroni_and_cheese_1", "basket_1_contain_region")]
    assert C.habitual_goal(C.CELLS["D3"]) == [("in", "alphabet_soup_1", "basket_1_contain_region")]  # the task moved


def test_the_scripted_policy_plans_the_expert_chunk_and_makes_placements_in_order():
    from sim_clients.libero.scripted import KEY, ScriptedPolicy

    policy = ScriptedPolicy(chunk=5)
    first = {"relation": "on", "holds": False, "object": [[0.1, 0.0, 0.95], [0.02, 0.02, 0.05]],
             "destination": [[0.3, 0.0, 0.9], [0.07, 0.07, 0.01]]}
    second = {"relation": "on", "holds": False, "object": [[-0.2, 0.0, 0.95], [0.02, 0.02, 0.05]],
              "destination": [[0.3, 0.2, 0.9], [0.07, 0.07, 0.01]]}
    view = {"episode": "x", "step": 10, "tcp": [0.0, 0.0, 1.2], "clauses": [first, second]}
    chunk = policy.infer({KEY: view})["actions"]
    assert chunk.shape == (5, 7) and np.all(chunk[:, 0] > 0) and np.all(chunk[:, 6] == -1.0)  # toward the first, open
    first["holds"] = True             # the first placement holds, but its hand has not let go: it goes on
    policy.experts["x"][1].phase = "lower"
    view["step"] = 15
    assert policy.infer({KEY: view})["actions"][0, 0] > 0 and policy.experts["x"][0] == 0
    policy.experts["x"][1].phase = "retreat"
    view["step"] = 20
    assert np.all(policy.infer({KEY: view})["actions"][:, 0] < 0)   # then it sets out for the second object
    assert policy.experts["x"][0] == 1
    first["holds"], view["step"] = False, 10   # the same id from its start again: a new episode
    assert policy.infer({KEY: view})["actions"][0, 0] > 0 and policy.experts["x"][0] == 0
    with pytest.raises(ValueError, match="diagnostic/libero"):
        policy.infer({"prompt": "x"})


@pytest.mark.parametrize("preset, cell_name", [("libero-openpi", "A1"), ("libero-openpi-object", "O6"),
                                               ("libero-openpi-living", "B2")])
def test_the_libero_openpi_presets_project_each_body_onto_its_pixel_of_the_image_openpi_sends(preset, cell_name):
    """The ``libero-openpi`` client profiles (proxy/derive/presets; a kitchen-table scene, a floor
    scene of LIBERO-Object, a living-room scene of LIBERO-10): a body's box centre, projected
    through the preset's camera, lands on a pixel of that body in the image as openpi's LIBERO
    example sends it (robosuite's render turned a half turn, resized with padding to 224), once
    the preset has undone its flip; the support plane is the host surface's top; the state
    decodes to the TCP LIBERO reports."""
    from proxy.derive.profile import load_profile

    profile = load_profile(preset)
    cell = C.CELLS[cell_name]
    world = LiberoWorld(C.bddl_path(cell))
    try:
        world.reset(C.initial_states(cell)[0][0], int(C.initial_states(cell)[1][0]))
        for _ in range(5):
            world.step(IDLE)
        seg = world.inner.sim.render(camera_name="agentview", width=256, height=256, segmentation=True)
        geoms = seg[..., 1] if seg.shape[-1] == 2 else seg[..., 0]
        sent = geoms[::-1, ::-1]    # openpi's img[::-1, ::-1] of robosuite's render
        idx = ((np.arange(224) + 0.5) * 256 / 224).astype(int)   # its resize to 224 (no padding for a square)
        seen = profile.image("base", sent[np.ix_(idx, idx)])
        camera = profile.camera("base")
        model = world.model
        hits = 0
        for e in world.entities():
            if e.kind == "region":
                continue
            (u, v), = camera.project(np.asarray([e.pos]))[0]
            geom = int(seen[int(v), int(u)])
            body = int(model.geom_bodyid[geom]) if 0 <= geom < model.ngeom else -1
            hits += body in world._bodies[e.name]
        assert hits >= len([e for e in world.entities() if e.kind != "region"]) - 1   # one may hide behind another
        assert profile.support_height == pytest.approx(world.surface_top(), abs=0.01)
        pos, rot, opening = profile.tool_pose(world.proprio())
        tcp, quat, fingers = world.tcp()
        assert np.abs(pos - tcp).max() < 1e-3 and opening == pytest.approx(fingers[0] - fingers[1], abs=1e-3)
    finally:
        world.close()


def test_frames_for_the_segmenter_are_labelled_where_the_replay_shows_each_entity(tmp_path):
    """`reguide-libero frames` (what ``reguide-proxy fit-detector`` fits the libero-openpi
    segmenter on): a recorded demonstration replayed, its agent view as openpi's example sends it
    with the preset's flip undone, each entity's box centre labelled with its type through the
    camera that rendered it, which in a table scene is the preset's own calibration."""
    from perception.segmenter import Segmenter
    from proxy.derive.fitting import read_frames
    from proxy.derive.profile import load_profile
    from sim_clients.libero.appearance import write
    from sim_clients.libero.record import record
    from stats.readers import read

    path = tmp_path / "o4_demo.hdf5"
    assert record(C.CELLS["O4"], 1, path)
    profile = load_profile("libero-openpi")
    summary = write([path], tmp_path / "frames.npz", profile, per_demo=2)
    frames, labels = read_frames(tmp_path / "frames.npz")
    assert summary["frames"] == len(frames) == 2 and frames[0].truth is not None and frames[1].truth is None
    preset = profile.camera("base")
    first = frames[0]
    assert np.allclose(first.camera.world_from_camera, preset.world_from_camera, atol=1e-4)
    assert first.camera.fx == pytest.approx(preset.fx, rel=1e-6) and first.support == pytest.approx(0.9, abs=0.02)
    names = Segmenter.label_names(labels)
    (demo,) = read(path)
    hits = 0
    for type_, centre in first.truth:
        (u, v), = first.camera.project(np.asarray([centre]))[0]
        hits += names[first.labels[int(v), int(u)]] == type_
    assert hits >= len(first.truth) - 1 and {x.name for x in labels} >= {"wine_bottle", "wine_rack"}
    assert first.rgb.shape == (224, 224, 3) and len(demo.entities) == len(first.truth)
