"""The cameras: RealSense D435i through `pyrealsense2`'s pipeline, and the twin's renders, behind
one `Camera` protocol; and what the policy is given of a frame.

`RealSenseCamera` opens a camera by serial number (``--base-camera SERIAL``) or plays a
recorded ``.db3`` file back through the same pipeline: colour and depth at 640 x 480 and
30 fps, depth aligned to colour (``rs.align``), the colour stream's intrinsics and the depth
sensor's scale, so that `Frame.depth` is in metres on the colour pixels. `record` writes frames
into such a file through librealsense's own recorder on a software device, which is how the
tests drive the real pipeline API without a camera, and how a twin run can be replayed.

A camera that delivers no frame within its timeout raises `CameraStalled`; the control loop
stops the arm on it.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from perception.camera import Intrinsics

from .errors import RobotError, RobotInputError

WIDTH, HEIGHT, FPS = 640, 480, 30
MAX_DEPTH = 10.0
"""[m] The D435i's useful range: the twin reports 0 (no return) past it, as the camera does."""


class CameraStalled(RobotError, RuntimeError):
    """A camera delivered no frame in time."""


@dataclass(frozen=True)
class Frame:
    rgb: np.ndarray          # (H, W, 3) uint8
    depth: np.ndarray        # (H, W) float32 [m] on the colour pixels, 0 where unknown
    intrinsics: Intrinsics
    stamp: float             # [s] capture time (monotonic for the twin, the device's clock otherwise)


class Camera(Protocol):
    def read(self, timeout: float = 1.0) -> Frame: ...

    def close(self) -> None: ...


def policy_image(rgb: np.ndarray, size: int | None) -> np.ndarray:
    """What the policy sees of a 640 x 480 frame: the centred 480 x 480 square, resized to
    `size` x `size` (the server's metadata says which; None keeps 480) by area averaging."""
    h, w = rgb.shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    square = rgb[top:top + side, left:left + side]
    if size is None or size == side:
        return np.ascontiguousarray(square)
    from PIL import Image

    return np.array(Image.fromarray(square).resize((size, size), Image.Resampling.BOX))


class RealSenseCamera:
    """A D435i (`serial`) or a recording of one (`file`), through `pyrealsense2`'s pipeline."""

    def __init__(self, serial: str | None = None, file: str | Path | None = None) -> None:
        import pyrealsense2 as rs

        if (serial is None) == (file is None):
            raise RobotInputError("a RealSense camera is opened by its serial number or from a recorded file, "
                                  "one of them")
        self._rs = rs
        self.pipeline = rs.pipeline()
        config = rs.config()
        if file is not None:
            if not Path(file).is_file():
                raise FileNotFoundError(f"RealSense recording {file}: no such file")
            config.enable_device_from_file(str(file), repeat_playback=False)
        else:
            config.enable_device(str(serial))
        config.enable_stream(rs.stream.depth, WIDTH, HEIGHT, rs.format.z16, FPS)
        config.enable_stream(rs.stream.color, WIDTH, HEIGHT, rs.format.rgb8, FPS)
        try:
            profile = self.pipeline.start(config)
        except RuntimeError as exc:
            what = f"file {file}" if file is not None else f"serial {serial}"
            raise CameraStalled(f"RealSense {what}: cannot start the pipeline ({exc})") from None
        device = profile.get_device()
        if file is not None:
            device.as_playback().set_real_time(False)   # every recorded frame, in order
        self.depth_scale = float(device.first_depth_sensor().get_depth_scale())
        k = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.intrinsics = Intrinsics(k.fx, k.fy, k.ppx, k.ppy, k.width, k.height)
        self.align = rs.align(rs.stream.color)
        self.name = str(serial or file)

    def read(self, timeout: float = 1.0) -> Frame:
        try:
            frames = self.align.process(self.pipeline.wait_for_frames(int(timeout * 1000)))
        except RuntimeError as exc:
            raise CameraStalled(f"RealSense {self.name}: no frame in {timeout:.1f} s ({exc})") from None
        depth, color = frames.get_depth_frame(), frames.get_color_frame()
        if not depth or not color:
            raise CameraStalled(f"RealSense {self.name}: a frame set without depth or colour")
        return Frame(np.asanyarray(color.get_data()).copy(),
                     np.asanyarray(depth.get_data()).astype(np.float32) * self.depth_scale,
                     self.intrinsics, color.get_timestamp() / 1000.0)

    def close(self) -> None:
        try:
            self.pipeline.stop()
        except RuntimeError:
            pass


def record(path: str | Path, frames: Iterable[Frame], serial: str = "000000000000", depth_unit: float = 0.001) -> Path:
    """Write `frames` into a RealSense recording (``.db3``) through librealsense's recorder on a
    software device: a file `RealSenseCamera(file=...)` plays back like a camera."""
    import pyrealsense2 as rs

    path = Path(path)
    if path.suffix != ".db3":
        raise RobotInputError(f"{path}: librealsense records .db3 files")
    frames = iter(frames)
    first = next(frames)
    k = first.intrinsics
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = k.width, k.height, k.fx, k.fy, k.cx, k.cy
    intr.model, intr.coeffs = rs.distortion.brown_conrady, [0.0] * 5
    device = rs.software_device()
    device.register_info(rs.camera_info.serial_number, serial)
    device.register_info(rs.camera_info.name, "Intel RealSense D435I")
    sensors, profiles = [], []
    for name, kind, uid, bpp, fmt in (("Stereo Module", rs.stream.depth, 0, 2, rs.format.z16),
                                      ("RGB Camera", rs.stream.color, 1, 3, rs.format.rgb8)):
        sensor = device.add_sensor(name)
        stream = rs.video_stream()
        stream.type, stream.uid, stream.index, stream.fmt, stream.bpp = kind, uid, 0, fmt, bpp
        stream.width, stream.height, stream.fps, stream.intrinsics = k.width, k.height, FPS, intr
        profiles.append(sensor.add_video_stream(stream, True))
        sensors.append(sensor)
    sensors[0].add_read_only_option(rs.option.depth_units, depth_unit)
    same = rs.extrinsics()
    same.rotation, same.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    profiles[0].register_extrinsics_to(profiles[1], same)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    recorder = rs.recorder(str(path), device)
    recorded = recorder.query_sensors()
    sink = rs.frame_queue(64)
    for sensor, profile in zip(recorded, profiles):
        sensor.open(profile)
        sensor.start(sink)
    for n, frame in enumerate([first, *frames]):
        stamp = n * 1000.0 / FPS
        z16 = np.clip(np.round(frame.depth / depth_unit), 0, 65535).astype(np.uint16)
        for sensor, profile, pixels, bpp in ((sensors[0], profiles[0], z16, 2),
                                             (sensors[1], profiles[1], np.ascontiguousarray(frame.rgb), 3)):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = pixels, bpp, bpp * k.width
            f.timestamp, f.domain, f.frame_number = stamp, rs.timestamp_domain.hardware_clock, n
            f.profile = profile.as_video_stream_profile()
            if bpp == 2:
                f.depth_units = depth_unit
            sensor.on_video_frame(f)
        time.sleep(0.005)   # the recorder writes from its own thread
    for sensor in recorded:
        sensor.stop()
        sensor.close()
    del recorder, recorded
    return path


class TwinCamera:
    """A camera of the twin (``base`` or ``wrist``), rendered at the D435i's resolution and
    intrinsics, colour and depth on the same pixels (as the aligned RealSense stream)."""

    def __init__(self, arm, name: str) -> None:
        import mujoco

        from . import twin

        self.arm, self.name = arm, name
        self.intrinsics = Intrinsics(twin.D435I["fx"], twin.D435I["fy"], WIDTH / 2, HEIGHT / 2, WIDTH, HEIGHT)
        self._make = lambda: mujoco.Renderer(arm.model, HEIGHT, WIDTH)
        self._renderer = None   # made by the thread that reads: a GL context is that thread's
        self.stalled = False    # a test's way to make it stop delivering

    def read(self, timeout: float = 1.0) -> Frame:
        if self.stalled:
            time.sleep(timeout)
            raise CameraStalled(f"twin camera {self.name}: no frame in {timeout:.1f} s")
        if self._renderer is None:
            self._renderer = self._make()
        with self.arm.lock:
            self._renderer.update_scene(self.arm.data, self.name)
            stamp = time.monotonic()
            rgb = self._renderer.render().copy()
            self._renderer.enable_depth_rendering()
            self._renderer.update_scene(self.arm.data, self.name)
            depth = self._renderer.render().astype(np.float32)
            depth[depth > MAX_DEPTH] = 0.0
            self._renderer.disable_depth_rendering()
        return Frame(rgb, depth, self.intrinsics, stamp)

    def release(self) -> None:
        """Free the renderer (from the thread that read: its GL context is that thread's); a
        later read makes a new one."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    close = release
