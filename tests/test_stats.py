"""Mining the demonstrations: known answers from synthetic demos, and the simulator's demos."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim_clients.record import demonstrate, write
from sim_clients.tasks import TRAIN
from stats import embedding
from stats.cli import main as stats_main
from stats.constants import Progress
from stats.errors import StatsInputError
from stats.events import demo_events
from stats.geometry import gripper_angle, rotations
from stats.mine import MiningConfig, destination_area, mine
from stats.readers import read, read_table, write_table
from stats.schema import load, validate
from stats.synthetic import SyntheticTruth, make_demos

TRUTH = SyntheticTruth()
CONFIG = MiningConfig(pos_scale=TRUTH.pos_scale, rot_scale=TRUTH.rot_scale)


@pytest.fixture(scope="module")
def synthetic():
    demos = make_demos(30)
    return demos, mine(demos, CONFIG)


def test_P1_tracking_gains_and_step_bounds_are_recovered(synthetic):
    _, s = synthetic
    g = s["global"]
    assert g["kappa_p"] == pytest.approx(TRUTH.kappa_p, abs=1e-3)
    assert g["kappa_R"] == pytest.approx(TRUTH.kappa_R, abs=1e-3)
    step = TRUTH.kappa_p * TRUTH.pos_scale * TRUTH.speed  # every moving frame of the approach
    assert g["step_approach"] == pytest.approx(step, rel=0.01)
    assert g["step_carry"] >= step * 0.99 and g["step_rot"] > 0


def test_G3_grasp_offset_and_rotation_are_recovered(synthetic):
    _, s = synthetic
    ref = next(x for x in s["slices"] if x["level"] == "task")
    np.testing.assert_allclose(ref["grasp_offset"], TRUTH.grasp_offset, atol=1e-3)
    w, x, y, z = ref["grasp_rotation"]
    assert Rotation.from_quat([x, y, z, w]).as_euler("ZYX")[0] == pytest.approx(TRUTH.grasp_yaw, abs=0.01)
    assert ref["yaw_free"] is False and 0 < ref["posture_tolerance"] < 0.5


def test_G5_release_offset_is_recovered(synthetic):
    _, s = synthetic
    cls = s["classes"]["dish"]
    np.testing.assert_allclose(cls["release_offset"][:2], TRUTH.release_offset, atol=1e-3)
    assert abs(cls["release_offset"][2]) < 1e-3  # set down on the surface


def test_G7_height_profile_is_recovered(synthetic):
    _, s = synthetic
    prof = s["classes"]["dish"]["profile"]
    d, med = np.asarray(prof["distance"]), np.asarray(prof["median"])
    ramp = (d > 0.02) & (d < 0.09)
    assert ramp.sum() >= 3
    np.testing.assert_allclose(med[ramp], TRUTH.profile(d[ramp]), atol=0.012)  # half a bin of the slope
    far = (d > 0.12) & (d < 0.3)
    np.testing.assert_allclose(med[far], TRUTH.carry_height, atol=1e-3)
    assert all(n >= CONFIG.min_bin_samples for n in prof["samples"])
    assert s["classes"]["dish"]["masked"] is False


def test_quantile_levels_are_parameters(synthetic):
    demos, s = synthetic
    looser = mine(demos, MiningConfig(pos_scale=TRUTH.pos_scale, rot_scale=TRUTH.rot_scale, upper=0.5, trigger=0.75))
    assert looser["global"]["step_carry"] <= s["global"]["step_carry"]
    assert looser["types"]["box"]["commitment_radius"] >= s["types"]["box"]["commitment_radius"]
    assert looser["config"]["upper"] == 0.5 and s["config"]["upper"] == 0.95


def test_declared_constants_are_in_the_file(synthetic):
    _, s = synthetic
    c = s["config"]
    assert (
        c["n_consecutive"],
        c["epsilon"],
        c["bin_width"],
        c["min_bin_samples"],
        c["min_class_demos"],
        c["engagement_window"],
        c["onset_height"],
        c["transports_per_stage"],
    ) == (3, 0.004, 0.02, 20, 10, 8, 0.03, 2)
    validate(s)


def test_csv_table_round_trips_to_the_same_statistics(tmp_path, synthetic):
    demos, s = synthetic
    write_table(tmp_path / "robot.csv", demos[:12])
    back = read_table(tmp_path / "robot.csv")
    assert [d.id for d in back] == [d.id for d in demos[:12]]
    a, b = mine(demos[:12], CONFIG), mine(back, CONFIG)
    band_a, band_b = a["global"].pop("close_band"), b["global"].pop("close_band")
    assert a["global"] == pytest.approx(b["global"]) and a["slices"] == b["slices"]
    assert band_a == pytest.approx(band_b)   # X1's close band survives the table too


@pytest.fixture(scope="module")
def sim_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "sim.hdf5"
    write(path, [demonstrate(task, seed) for task in TRAIN.values() for seed in range(5)])
    return path


def test_S7_the_engines_progress_rule_never_stalls_for_N_steps_on_a_demonstration(sim_file):
    """N is one more than the longest stall of the approach demonstrations, measured with the
    rule the engine applies (`Progress`, in units of s and s_R): replayed through that rule, no
    demonstrated approach reaches N, and the longest one reaches N - 1."""
    demos = read(sim_file)
    s = mine(demos)
    g, cfg = s["global"], MiningConfig()
    longest = 0
    for demo in (d for d in demos if len(d.clauses) == 1 and d.clauses[0].relation != "push_toward"):
        ev = demo_events(demo, cfg.engagement_window, cfg.onset_height)[0]
        if not ev.complete:
            continue
        rot = rotations(demo.ee_quat)
        rule = Progress(g["step_approach"], g["step_rot"])
        for t in range(ev.start, ev.engagement + 1):
            since = rule.update(t, float(np.linalg.norm(demo.ee_pos[t] - demo.ee_pos[ev.engagement])),
                                float(gripper_angle(rot[ev.engagement], rot[t : t + 1])[0]), float(demo.gripper[t]))
            longest = max(longest, since)
    assert longest == g["N"] - 1


def test_G11_the_demonstrated_dwell_counts_the_frames_the_proxys_dwelling_test_counts(sim_file):
    """The proxy counts a held object's dwell with `carry.dwelling_at` (within the carry radius
    of the destination's footprint); the mined Q.95 dwell must count the same frames, or a
    demonstration-like carry over a wide destination outlasts it and is transported again."""
    from proxy.guidance.carry import dwelling_at
    from proxy.side_channel import Entity

    demos = read(sim_file)
    s = mine(demos)
    cfg, counts = MiningConfig(), {}
    for demo in demos:
        for clause, ev in zip(demo.clauses, demo_events(demo, cfg.engagement_window, cfg.onset_height)):
            if not ev.complete or clause.relation == "push_toward":
                continue
            fixture = demo.entity(clause.destination)
            radius, dwell = (s["classes"][fixture.cls or fixture.type][k] for k in ("carry_radius", "dwell_steps"))
            frames = np.arange(ev.onset, ev.termination + 1)
            centre, half = destination_area(demo, clause, frames)   # the side channel's box of the destination
            near = sum(dwelling_at(Entity("d", "region", c, np.r_[1.0, 0, 0, 0], half, "none", None, None), radius,
                                   demo.entity_pos[t, demo.index(clause.object), :2]) for t, c in zip(frames, centre))
            counts.setdefault(clause.destination, []).append((near, dwell))
    assert counts
    for dest, pairs in counts.items():
        over = sum(near > dwell for near, dwell in pairs)
        assert over <= max(1, 0.1 * len(pairs)), (dest, pairs)


def test_mining_the_simulators_demonstrations(sim_file):
    s = mine(read(sim_file))
    validate(s)
    g = s["global"]
    assert 0 < g["kappa_p"] <= 1 and 0 < g["kappa_R"] <= 1
    for key in ("step_approach", "step_carry", "step_rot"):
        assert np.isfinite(g[key]) and g[key] > 0
    # G12: at the default level 1.0 the envelope is the range of the commands the demonstrator gave
    # (it saturates its translation while approaching), never the smaller realised-step bound
    assert 0.9 <= g["envelope_approach"] <= np.sqrt(3) + 1e-6 and 0 < g["envelope_rot"] <= np.sqrt(3) + 1e-6
    assert g["envelope_approach"] * g["kappa_p"] * s["config"]["pos_scale"] > g["step_approach"]
    trained = {t.layout.entity(c.object).type for t in TRAIN.values() for c in t.clauses if c.relation != "push_toward"}
    for t in trained:
        assert s["types"][t]["commitment_radius"] is not None and s["types"][t]["commitment_radius"] >= 0, t
    for name, cls in s["classes"].items():
        if cls["demos"] >= s["config"]["min_class_demos"]:
            assert cls["profile"] is not None, name
    assert s["classes"]["shelf"]["masked"] in (True, False)
    assert {"plate", "basket", "stove"} <= {n for n, c in s["classes"].items() if c["profile"]}


def test_G1_a_square_box_is_not_yaw_free_a_round_object_is(sim_file):
    """Found by the learned backbone (D4): the milk carton's footprint is square, so it was
    taken as rotationally symmetric and its grasp yaw-free. A transport then kept a hand turned
    45 degrees to its faces, and the open jaws (8 cm) came down on its 9.9 cm diagonal. A square
    box (its top fills its footprint) is now seen modulo a quarter turn: its grasp constrains the
    yaw. A can, a bottle and a bowl stay yaw-free."""
    s = mine(read(sim_file))
    assert s["types"]["carton"]["symmetric"] is False and s["types"]["cheese_box"]["symmetric"] is False
    assert all(s["types"][t]["symmetric"] for t in ("can", "bottle", "bowl", "jar"))
    by_type = {}
    for x in s["slices"]:
        by_type.setdefault(x["type"], set()).add(x["yaw_free"])
    assert by_type["carton"] == {False} and by_type["can"] == {True}
    carton = next(x for x in s["slices"] if x["type"] == "carton" and x["level"] == "type")
    w, x, y, z = carton["grasp_rotation"]   # the demonstrator's grasp, square to a face of the frame
    yaw = Rotation.from_quat([x, y, z, w]).as_euler("ZYX")[0]
    assert abs((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4) < 0.1
    assert carton["yaw_tolerance"] is not None


def test_S1_first_frames_retrieve_their_own_training_scene(sim_file):
    s = mine(read(sim_file))
    library = {k: np.asarray(v["embedding"]) for k, v in s["scenes"].items()}
    assert len(library) == 3
    for demo in read(sim_file):
        assert embedding.nearest(embedding.embed(demo.first_frame), library)[0] == demo.scene


def _tiny_onnx_encoder(path):
    """A fixed 'pretrained' encoder for the test: a 4x4 average pool then a global pool of
    colour contrasts (a 1x1 convolution), as an ONNX file like an exported ResNet would be."""
    from onnx import TensorProto, helper, numpy_helper, save

    w = numpy_helper.from_array(
        np.array([[1, -1, 0], [0, 1, -1], [1, 0, -1], [1, 1, 1]], np.float32).reshape(4, 3, 1, 1), "w"
    )
    graph = helper.make_graph(
        [
            helper.make_node("AveragePool", ["x"], ["p"], kernel_shape=[4, 4], strides=[4, 4]),
            helper.make_node("Conv", ["p", "w"], ["y"]),
            helper.make_node("Flatten", ["y"], ["z"]),
        ],
        "tiny",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 32, 32])],
        [helper.make_tensor_value_info("z", TensorProto.FLOAT, [1, 256])],
        [w],
    )
    save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), str(path))


def test_S1_a_pretrained_onnx_encoder_embeds_for_mining_and_retrieval(tmp_path, sim_file):
    """--scene-encoder onnx:PATH: mining embeds the first frames with it, the statistics file
    names it, and the engine retrieves with the same one; a missing model is a clear error."""
    pytest.importorskip("onnxruntime")
    model = tmp_path / "encoder.onnx"
    _tiny_onnx_encoder(model)
    demos = read(sim_file)
    s = mine(demos, MiningConfig(scene_encoder=f"onnx:{model}"))
    assert s["config"]["scene_encoder"] == f"onnx:{model}"
    library = {k: np.asarray(v["embedding"]) for k, v in s["scenes"].items()}
    assert {len(v) for v in library.values()} == {256}
    path = tmp_path / "stats.json"
    path.write_text(json.dumps(s))
    from proxy.guidance.engine import GuidanceConfig, GuidanceEngine
    from proxy.guidance.profiles import PROFILES

    engine = GuidanceEngine(load(path), GuidanceConfig(profile=PROFILES["delta-eef"]))
    hits = [engine.habits.retrieve(d.first_frame) == d.scene for d in demos]
    assert np.mean(hits) >= 0.9, hits
    with pytest.raises(ValueError, match="cannot load the ONNX model"):
        MiningConfig(scene_encoder=f"onnx:{tmp_path / 'missing.onnx'}")
    model.unlink()
    with pytest.raises(StatsInputError, match="scene_encoder"):
        load(path)


def test_slice_fall_back_order(tmp_path, sim_file):
    path = tmp_path / "stats.json"
    path.write_text(json.dumps(mine(read(sim_file))))
    st = load(path)
    assert st.slice("bowl", task="goal_bowl_plate").level == "task"
    assert st.slice("bowl", task="unknown", destination="plate_1").level == "destination"
    assert st.slice("bowl", task="unknown", destination="nowhere", cls="stove").level == "class"
    # A class the bowl never went to, but others did: the bowl's class with the closest release tilt.
    closest = st.slice("bowl", task="unknown", cls="basket")
    assert closest.level == "class" and closest.cls in ("plate", "stove")
    assert st.slice("bowl", task="unknown", cls="drawer").level == "type"  # no statistics for that class at all
    assert st.slice("bowl").level == "type"
    assert st.slice("no_such_type") is None


def _copy_without(src, dst, path_in_file):
    with h5py.File(src, "r") as a, h5py.File(dst, "w") as b:
        for k in a:
            a.copy(k, b)
        del b[path_in_file]


def test_malformed_files_say_what_is_wrong(tmp_path, sim_file):
    _copy_without(sim_file, tmp_path / "a.hdf5", "data/demo_3/obs/ee_pos")
    with pytest.raises(StatsInputError, match=r"a\.hdf5, demo demo_3, field ee_pos: missing"):
        read(tmp_path / "a.hdf5")
    with h5py.File(sim_file, "r") as a, h5py.File(tmp_path / "b.hdf5", "w") as b:
        a.copy("data", b)
        actions = b["data/demo_1/actions"][()]
        del b["data/demo_1/actions"]
        b["data/demo_1/actions"] = actions[:, :5]
    with pytest.raises(StatsInputError, match=r"demo demo_1, field actions: shape \(\d+, 5\), expected"):
        read(tmp_path / "b.hdf5")
    (tmp_path / "c.csv").write_text("demo,t\n")
    (tmp_path / "c.meta.json").write_text('{"demos": {}}')
    with pytest.raises(StatsInputError, match=r"c\.csv, field ee_x: missing column"):
        read(tmp_path / "c.csv")
    with pytest.raises(StatsInputError, match="unknown extension"):
        read(tmp_path / "c.meta.json")
    bad = mine(read(sim_file))
    del bad["global"]["kappa_p"]
    (tmp_path / "s.json").write_text(json.dumps(bad))
    with pytest.raises(StatsInputError, match=r"s\.json, field global/kappa_p: missing"):
        load(tmp_path / "s.json")


def test_cli_mine_show_plot(tmp_path, sim_file, capsys):
    out = tmp_path / "stats.json"
    assert stats_main(["mine", str(sim_file), "-o", str(out), "--upper", "0.9"]) == 0
    assert load(out).config.upper == 0.9
    assert stats_main(["show", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "tracking gains" in shown and "bowl" in shown and "basket" in shown
    assert stats_main(["plot", str(out), "-o", str(tmp_path / "fig")]) == 0
    pngs = sorted(p.name for p in (tmp_path / "fig").glob("*.png"))
    assert pngs == ["height_profiles.png", "shapes.png", "types.png"]
    assert all((tmp_path / "fig" / p).stat().st_size > 10_000 for p in pngs)
    assert stats_main(["show", str(tmp_path / "missing.json")]) == 1
    assert "no such file" in capsys.readouterr().err
