"""The robot client (#14): the 10 Hz loop on the twin through the real proxy to a real openpi
server process, the clean stops, the RealSense pipeline on a recording, the SDK's own XArmAPI."""

import sys

import numpy as np
import pytest

from proxy.procs import ManagedProcess, free_port, start_proxy
from robot_client import camera, scripted, twin, xarm6
from robot_client.arm import Arm, ArmError
from robot_client.loop import ControlLoop, LoopStopped, Observer, tool_pose

CUBE = twin.TwinObject("red_cube", "box", (0.025, 0.025, 0.025), (0.42, 0.1), (0.8, 0.2, 0.2, 1))


@pytest.fixture
def scripted_server():
    port = free_port()
    argv = [sys.executable, "-m", "robot_client.cli", "serve-scripted", "--port", str(port)]
    with ManagedProcess("scripted", argv, "127.0.0.1", port).wait_healthy() as proc:
        yield proc


def _client(url):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    host, port = url.removeprefix("ws://").split(":")
    return WebsocketClientPolicy(host, int(port))


def _twin_loop(client, ticks_metadata=None, done=None):
    arm = Arm(twin.TwinArm((CUBE,)))
    cams = {"base": camera.TwinCamera(arm.sdk, "base"), "wrist": camera.TwinCamera(arm.sdk, "wrist")}
    observe = Observer(arm, cams, "reach over the cube", "test-0", ticks_metadata or client.get_server_metadata())
    arm.start()
    return arm, cams, ControlLoop(arm, client, observe, replan_steps=5, server_timeout=5.0, done=done)


def test_an_episode_on_the_twin_through_the_proxy_to_an_openpi_server(scripted_server, tmp_path):
    model = tmp_path / "xarm6.xml"
    model.write_text(twin.arm_spec(fingers=False).to_xml())
    with start_proxy([scripted_server.url], extra=["--profile", "joint", "--robot-model", str(model)]) as proxy:
        client = _client(proxy.url)
        arm, _, loop = _twin_loop(client)
        log = loop.run(60)
        q = arm.joints()
        arm.sdk.disconnect()
    assert len(log.start) == 60 and log.first_action_s is not None
    assert np.max(np.abs(q - scripted.REACH)) < 0.05, q          # it went where the policy sent it
    assert arm.sdk.get_gripper_position()[1] < 100                 # and closed the gripper there
    assert len(log.jitter_ms()) == 60 and len(log.busy_ms) == 60   # timing is logged per tick (figures: docs/robot.md)
    assert sum(arm.safety.counts.values()) == 0


def test_a_lost_server_stops_the_arm(scripted_server):
    client = _client(scripted_server.url)
    arm, _, loop = _twin_loop(client)
    killed = []

    def done():
        if len(loop.log.start) == 8:
            scripted_server.kill()
            killed.append(True)
        return False

    loop.done = done
    with pytest.raises(LoopStopped, match="server"):
        loop.run(200)
    assert killed and arm.sdk.state == 4 and len(loop.log.start) < 40
    arm.sdk.disconnect()


class _Replies:
    """An in-process stand-in for the client whose chunks a test chooses."""

    def __init__(self, chunks):
        self.chunks = list(chunks)

    def infer(self, obs):
        return {"actions": self.chunks.pop(0) if self.chunks else self.chunks_last}

    def get_server_metadata(self):
        return {}


def _hold(rows=10, q=xarm6.HOME):
    return np.tile(np.r_[q, 0.0], (rows, 1))


def test_a_nan_action_stops_the_arm():
    bad = _hold()
    bad[3, 2] = np.nan
    arm, _, loop = _twin_loop(_Replies([_hold(), bad, _hold()]), {})
    with pytest.raises(LoopStopped, match="NaN"):
        loop.run(100)
    assert arm.sdk.state == 4
    arm.sdk.disconnect()


def test_a_malformed_chunk_stops_the_arm():
    arm, _, loop = _twin_loop(_Replies([_hold(), np.zeros((10, 3))]), {})
    with pytest.raises(LoopStopped, match="shape"):
        loop.run(100)
    assert arm.sdk.state == 4
    arm.sdk.disconnect()


def test_a_camera_that_stops_delivering_stops_the_arm():
    replies = _Replies([_hold() for _ in range(50)])
    arm, cams, loop = _twin_loop(replies, {})

    def done():
        if len(loop.log.start) == 6:
            cams["wrist"].stalled = True
        return False

    loop.done = done
    with pytest.raises(LoopStopped, match="twin camera wrist"):
        loop.run(200)
    assert arm.sdk.state == 4
    arm.sdk.disconnect()


def test_the_observation_carries_the_kinematics_for_the_joint_profile():
    arm = Arm(twin.TwinArm((CUBE,), realtime=False))
    cams = {"base": camera.TwinCamera(arm.sdk, "base"), "wrist": camera.TwinCamera(arm.sdk, "wrist")}
    obs = Observer(arm, cams, "p", "e", {"image_size": 96})(3)
    assert obs["observation/image"].shape == (96, 96, 3) and obs["observation/state"].shape == (7,)
    assert np.allclose(obs["reguide/joints"], xarm6.HOME)
    pos, quat = tool_pose(xarm6.HOME)
    assert np.allclose(obs["reguide/ee_pos"], arm.sdk.data.site_xpos[arm.sdk._tcp], atol=1e-9)
    assert np.allclose(quat, [1, 0, 0, 0], atol=1e-9)   # at home the tool frame is ReGuide's identity


def test_the_realsense_pipeline_plays_a_recording_of_the_twin(tmp_path):
    arm = twin.TwinArm((CUBE,), realtime=False)
    cam = camera.TwinCamera(arm, "base")
    frames = [cam.read() for _ in range(4)]
    path = camera.record(tmp_path / "base.db3", frames)
    rs = camera.RealSenseCamera(file=path)
    got = rs.read()
    assert rs.intrinsics == frames[0].intrinsics and rs.depth_scale == pytest.approx(0.001)
    assert np.array_equal(got.rgb, frames[0].rgb)
    seen = frames[0].depth > 0
    error = np.abs(got.depth - frames[0].depth)[seen & (got.depth > 0)]
    assert np.median(error) < 1e-3            # z16 at 1 mm: what the aligned depth loses
    played = 1
    with pytest.raises(camera.CameraStalled):  # the recording ends: no more frames than it holds
        for _ in range(len(frames) + 2):
            rs.read(timeout=0.5)
            played += 1
    assert played <= len(frames)   # (the playback's syncer may drop a set at the end of the file)
    rs.close()
    with pytest.raises(ValueError, match="serial number or from a recorded file"):
        camera.RealSenseCamera()


def test_the_sdks_xarmapi_without_a_connection_is_refused_with_the_reason():
    from xarm.wrapper import XArmAPI

    arm = Arm(XArmAPI("192.168.1.222", do_not_open=True, is_radian=True))
    with pytest.raises(ArmError, match="not connected"):
        arm.start()
    with pytest.raises(ArmError, match="not connected|SDK code"):
        arm.joints()


def test_an_arm_with_a_controller_error_is_not_started_and_says_what_it_is():
    sdk = twin.TwinArm(realtime=False)
    sdk._fault(23)
    arm = Arm(sdk)
    with pytest.raises(ArmError, match="23 \\(Joints Angle Exceed Limit\\).*recover"):
        arm.start()
    assert arm.recover().error == 23 and arm.status().error == 0
    sdk.disconnect()


def test_a_scene_that_does_not_register_stops_before_any_motion():
    from perception.register import Declared, RegistrationError
    from robot_client.perception import Calibration, RobotPerception, SceneFile

    arm = Arm(twin.TwinArm((CUBE,)))
    cams = {"base": camera.TwinCamera(arm.sdk, "base"), "wrist": camera.TwinCamera(arm.sdk, "wrist")}
    ghost = SceneFile("put the blue ball on the mat", (
        Declared("blue_ball", "object", 0.2, (0.2, 0.2)), Declared("mat", "fixture", 0.004, (0.3, 0.3))),
        ({"object": "blue_ball", "destination": "mat", "relation": "on"},))
    observe = Observer(arm, cams, ghost.instruction, "x", {}, RobotPerception(arm, ghost, Calibration.twin(arm.sdk)))
    arm.start()
    loop = ControlLoop(arm, _Replies([_hold()]), observe)
    with pytest.raises(RegistrationError, match="blue_ball|mat"):
        loop.run(20)
    assert arm.sdk.state == 4 and len(loop.log.start) == 0 and arm.sdk._ctl.target is None
    arm.sdk.disconnect()
