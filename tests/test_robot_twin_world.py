"""The twin's tabletop, its demonstrator and its statistics, and a guided episode through the
proxy's joint profile (#14)."""

import sys

import numpy as np
import pytest

from proxy.procs import ManagedProcess, free_port, start_proxy
from robot_client import demonstrator as D
from robot_client import tasks as T
from robot_client import twin
from robot_client.arm import Arm
from robot_client.camera import TwinCamera
from robot_client.grounding import TwinOracle
from robot_client.loop import ControlLoop, Observer
from robot_client.perception import Calibration, RobotPerception, SceneFile, twin_scene


def test_the_protocol_has_15_cells_of_10_layouts_none_solved_at_the_start():
    axes = [c.axis for c in T.CELLS.values()]
    assert (axes.count("train"), axes.count("recombined"), axes.count("unseen")) == (5, 8, 2)
    trained = {(t.object, t.destination) for t in T.TRAIN.values()}
    for cell in T.CELLS.values():
        pairing = (cell.task.object, cell.task.destination)
        assert (pairing in trained) == (cell.axis == "train"), cell.name
        for k in (0, T.LAYOUTS - 1):
            objects = T.layout(cell, k)
            assert {o.name for o in objects} >= {cell.task.object, cell.task.destination}
            arm = twin.TwinArm(objects, realtime=False)
            arm.advance(0.3)
            assert not D.placed(arm, cell.task), (cell.name, k)
            arm.disconnect()
    assert T.layout(T.CELLS["R1"], 3) == T.layout(T.CELLS["R1"], 3)   # shared by every method
    with pytest.raises(ValueError, match="layouts 0..9"):
        T.layout(T.CELLS["R1"], 10)


@pytest.mark.parametrize("task", list(T.TRAIN))
def test_the_demonstrator_does_each_training_task(task):
    results = [D.demonstrate(T.TRAIN[task], T.demo_seed(T.TRAIN[task], k)).success for k in range(3)]
    assert sum(results) >= 2, results


@pytest.fixture(scope="module")
def twin_stats(tmp_path_factory):
    import json

    from stats.constants import MiningConfig
    from stats.mine import mine
    from stats.readers import read

    out = tmp_path_factory.mktemp("twin")
    D.record(out / "demos.csv", list(T.TRAIN.values()), 4)
    demos = read(out / "demos.csv")
    path = out / "stats.json"
    path.write_text(json.dumps(mine(demos, MiningConfig(actions="pose"))))
    return path


def test_twin_demonstrations_mine_into_statistics_with_unit_gains(twin_stats):
    from stats.schema import load

    stats = load(twin_stats)
    assert stats.globals.kappa_p == 1.0 and stats.config.pos_scale == 1.0 and stats.config.actions == "pose"
    assert 0.005 < stats.globals.envelope_approach < 0.05     # metres a tick: the demonstrator's 12-18 cm/s
    assert {"red_cube", "green_bar", "yellow_can"} <= set(stats.types)


@pytest.mark.parametrize("source", ["oracle", "perception"])
def test_a_guided_twin_episode_through_the_joint_profile(twin_stats, tmp_path, source):
    model = tmp_path / "xarm6.xml"
    model.write_text(twin.arm_spec(fingers=False).to_xml())
    port = free_port()
    argv = [sys.executable, "-m", "robot_client.cli", "serve-scripted", "--port", str(port)]
    with ManagedProcess("scripted", argv, "127.0.0.1", port).wait_healthy() as server, \
            start_proxy([server.url], extra=["--profile", "joint", "--robot-model", str(model), "--stats",
                                             str(twin_stats), "--replan-steps", "5"]) as proxy:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        cell = T.CELLS["R1"]
        objects = T.layout(cell, 0)
        arm = Arm(twin.TwinArm(objects))
        cams = {"base": TwinCamera(arm.sdk, "base"), "wrist": TwinCamera(arm.sdk, "wrist")}
        client = WebsocketClientPolicy("127.0.0.1", proxy.port)
        if source == "oracle":
            grounding = TwinOracle(arm.sdk, objects, cell.task)
        else:
            grounding = RobotPerception(arm, twin_scene(objects, cell.task), Calibration.twin(arm.sdk))
        observe = Observer(arm, cams, cell.task.instruction, "R1-0", client.get_server_metadata(), grounding)
        arm.start()
        loop = ControlLoop(arm, client, observe, 5)
        loop.run(30)
        arm.sdk.disconnect()
    modes = {r.get("mode") for r in loop.replies}
    assert modes and modes <= {"policy", "transport", "passthrough"}
    # the guidance read the twin's side channel and the task: the instructed referent is the cube
    assert {r.get("instructed") for r in loop.replies} == {"red_cube"}, loop.replies
    assert all(r.get("phase") for r in loop.replies)
    assert all(np.isfinite(loop.log.query_ms))


def test_the_twin_backbone_learns_joint_actions_and_answers_absolute_targets(tmp_path):
    from robot_client import backbone, xarm6
    from sim_clients.backbones.visuomotor.model import load
    from sim_clients.backbones.visuomotor.policy import VisuomotorPolicy

    history = backbone.train(tmp_path, ["cube_plate"], 2, epochs=4, image_size=64, workers=1, lr=1e-3)
    losses = [h["train_loss"] for h in history]
    assert losses[-1] < losses[0], losses
    net = load(tmp_path)
    assert net.config.state_layout == "plain" and net.config.relative_actions == 6
    arm = Arm(twin.TwinArm(T.layout(T.CELLS["T1"], 0), realtime=False))
    cams = {"base": TwinCamera(arm.sdk, "base"), "wrist": TwinCamera(arm.sdk, "wrist")}
    obs = Observer(arm, cams, T.TRAIN["cube_plate"].instruction, "x", {"image_size": 64})(0)
    actions = VisuomotorPolicy(net, 10).infer(obs)["actions"]
    assert actions.shape == (10, 7)
    # absolute joint targets about the current joints (the relative columns added back), unclipped
    assert np.max(np.abs(actions[:, :6] - np.asarray(xarm6.HOME))) < 1.0
    assert np.max(np.abs(actions[:, :6])) > 1.0     # joint 5 sits at 1.4 rad: not clipped into [-1, 1]


def test_perception_on_the_twin_registers_the_table_as_the_oracle_sees_it():
    cell = T.CELLS["T1"]
    objects = T.layout(cell, 0)
    arm = Arm(twin.TwinArm(objects, realtime=False))
    arm.sdk.advance(0.3)
    cams = {"base": TwinCamera(arm.sdk, "base"), "wrist": TwinCamera(arm.sdk, "wrist")}
    frames = {n: c.read() for n, c in cams.items()}
    got = RobotPerception(arm, twin_scene(objects, cell.task), Calibration.twin(arm.sdk))(frames, 0, arm.joints())
    truth = {e["name"]: e["pos"] for e in TwinOracle(arm.sdk, objects, cell.task)({}, 0)["reguide/entities"]}
    seen = {e["name"]: e["pos"] for e in got["reguide/entities"]}
    assert set(seen) == set(truth)
    errors = {n: float(np.linalg.norm(seen[n][:2] - truth[n][:2])) for n in truth}
    assert max(errors.values()) < 0.01, errors
    assert got["reguide/task"]["clauses"][0]["destination"] == "blue_plate/surface"


def test_a_bad_scene_or_calibration_file_is_refused_naming_what_is_wrong(tmp_path):
    import json

    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({"instruction": "put the cube on the plate",
                                 "entities": [{"name": "cube", "kind": "object", "height": 0.04}],
                                 "clauses": [{"object": "cube", "destination": "plate"}]}))
    with pytest.raises(ValueError, match="entity 0 has no field 'footprint'"):
        SceneFile.load(scene)
    scene.write_text(json.dumps({"instruction": "x", "entities": [
        {"name": "cube", "kind": "object", "height": 0.04, "footprint": [0.04, 0.04]}],
        "clauses": [{"object": "cube", "destination": "plate"}]}))
    with pytest.raises(ValueError, match="destination 'plate' is not a declared entity"):
        SceneFile.load(scene)
    calibration = tmp_path / "calibration.json"
    calibration.write_text(json.dumps({"base_camera": np.eye(4).tolist(), "hand_eye": (2 * np.eye(4)).tolist()}))
    with pytest.raises(ValueError, match="not a rigid transform"):
        Calibration.load(calibration)
    calibration.write_text(json.dumps({"base_camera": np.eye(4).tolist()}))
    with pytest.raises(ValueError, match="hand_eye"):
        Calibration.load(calibration)


def test_the_robot_protocol_bench_takes_the_simulated_benchs_guided_methods():
    from robot_client.bench import _proxy_flags

    assert _proxy_flags(("bare", "reguide", "reguide:X1+X2+X3")) == {"reguide": ["--beyond", "none"],   # the paper's
                                                                    "reguide:X1+X2+X3": ["--beyond", "X1,X2,X3"]}
    for bad in ("reguide:zero", "reguide:perception", "reguide:X9", "guided"):
        with pytest.raises(ValueError, match="--methods"):
            _proxy_flags((bad,))


def test_the_robot_protocol_bench_writes_the_shared_report(twin_stats, tmp_path):
    """The protocol's runner end to end on one cell with the scripted reach behind the real
    servers, in lockstep with the twin: the same results and report as the simulated bench."""
    import json

    from robot_client.bench import AXES, RobotBenchConfig, run

    results = run(RobotBenchConfig(stats=twin_stats, out=tmp_path, cells="R1", layouts=1, ticks=30))
    assert set(results["methods"]) == {"bare", "reguide"}
    episode = results["methods"]["reguide"]["R1"]["episodes"][0]
    assert episode["steps"] == 30 and episode["stopped"] is None and len(episode["timeline"]) >= 5
    report = (tmp_path / "report.md").read_text()
    assert "| method | " + " | ".join(AXES.values()) in report
    assert json.loads((tmp_path / "results.json").read_text())["axes"] == list(AXES.values())
