"""Frame sources on a real video file written with OpenCV, the observation builder and the frame encoding."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from nr3d_clients.camera import (
    CaptureSource,
    ObservationBuilder,
    RenderSource,
    encode_observation,
    open_source,
    source_kind,
)

from nr3d_serve import protocol
from nr3d_serve.errors import ConfigError, TransportError
from nr3d_serve.spec import CameraSpec, PolicySpec, intrinsics_from_fov

H, W, N = 48, 64, 12


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """12 frames at 30 fps; frame i is a flat colour whose red channel encodes i, a white square at the left."""
    path = tmp_path_factory.mktemp("video") / "clip.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (W, H))
    assert out.isOpened()
    for i in range(N):
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[..., 0] = 20 * i  # red
        rgb[..., 2] = 200  # blue
        rgb[10:20, 5:15] = 255
        out.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    out.release()
    return path


def test_source_kinds_come_from_the_target():
    assert source_kind("0") == "device"
    assert source_kind("/dev/video2") == "device"
    assert source_kind("rtsp://192.0.2.1/cam") == "stream"
    assert source_kind("clip.mp4") == "video"


def test_video_file_delivers_rgb_frames_in_order_with_capture_stamps_then_reports_the_end(video):
    with open_source(str(video), "front", fov_deg=60.0, timeout_s=1.0) as src:
        assert isinstance(src, CaptureSource)
        np.testing.assert_allclose(src.intrinsics, intrinsics_from_fov(H, W, 60.0))
        reds, stamps = [], []
        with pytest.raises(TransportError, match=r"camera 'front'.*stopped delivering: reached the end"):
            for _ in range(N + 2):
                rgb, stamp = src.read()
                assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
                # RGB order, not OpenCV's BGR: blue is the strong channel of the flat region
                assert rgb[40, 50, 2] > 150 and rgb[15, 10].min() > 200
                reds.append(int(rgb[40, 50, 0]))
                stamps.append(stamp)
                before = time.time_ns()
                assert before - stamp < 1e9
        assert len(reds) >= 3 and reds == sorted(reds)  # newest frame wins, never an older one
        assert stamps == sorted(stamps)


def test_looping_file_keeps_delivering(video):
    with open_source(str(video), "front", fov_deg=60.0, loop=True) as src:
        for _ in range(N + 5):
            src.read()


def test_missing_file_unopenable_stream_and_unknown_intrinsics_are_reported(video, tmp_path):
    with pytest.raises(ConfigError, match=r"nope\.mp4.*does not exist"):
        open_source(str(tmp_path / "nope.mp4"), "front", fov_deg=60)
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(b"this is not a video" * 10)
    with pytest.raises(TransportError, match="camera 'front'"):
        open_source(str(garbage), "front", fov_deg=60)
    with pytest.raises(ConfigError, match="intrinsics unknown"):
        open_source(str(video), "front")
    with pytest.raises(ConfigError, match="positive focal"):
        open_source(str(video), "front", intrinsics=np.zeros((3, 3)))


def test_observation_resizes_to_the_policy_and_scales_intrinsics(video):
    spec = PolicySpec(
        cameras=(CameraSpec("front", 24, 32), CameraSpec("side", 48, 64)),
        state_names=("a",),
        action_names=("a",),
        action_kinds=("continuous",),
        chunk_size=4,
        fps=30.0,
    )
    k = intrinsics_from_fov(H, W, 50.0)
    side = RenderSource("side", lambda: np.full((H, W, 3), 7, np.uint8), k)
    with open_source(str(video), "front", fov_deg=50.0, loop=True) as front:
        observe = ObservationBuilder(spec, [front, side], lambda: np.array([0.25]))
        t0 = time.time_ns()
        obs = observe()
    assert obs.images["front"].shape == (24, 32, 3) and obs.images["side"].shape == (48, 64, 3)
    np.testing.assert_allclose(obs.intrinsics["front"], intrinsics_from_fov(24, 32, 50.0), rtol=1e-6)
    assert obs.stamp_ns <= t0 + 1e9 and obs.seq == 1 and observe().seq == 2
    # the frame message carries it all: JPEG per camera, state, intrinsics, stamp, seq
    msg = protocol.decode_frame(encode_observation(obs, "koch1"))
    assert msg.robot_id == "koch1" and msg.seq == 1 and msg.stamp_ns == obs.stamp_ns
    assert [im.camera for im in msg.images] == ["front", "side"]
    assert all(im.encoding == "jpeg" for im in msg.images)
    dec = cv2.imdecode(np.frombuffer(msg.images[1].data, np.uint8), cv2.IMREAD_COLOR)
    assert dec.shape == (48, 64, 3) and abs(int(dec.mean()) - 7) <= 2
    np.testing.assert_allclose(msg.intrinsics["front"], obs.intrinsics["front"])
    np.testing.assert_allclose(msg.state, [0.25])


def test_render_source_that_stops_is_reported():
    src = RenderSource("top", lambda: np.zeros((4, 4, 3), np.uint8), np.eye(3))
    src.read()
    src.failed = "cable unplugged"
    with pytest.raises(TransportError, match="camera 'top' stopped delivering: cable unplugged"):
        src.read()


def test_real_robot_reads_its_cameras_and_the_bridge_state(video):
    """RealRobot wiring on a virtual CAN bus: simulated motor firmware (no physics) answers the real Bridge."""
    import can
    from nr3d_clients.arm_config import KOCH_JOINTS, koch_bridge_config, koch_sim_motor_configs
    from nr3d_clients.robot import RealRobot
    from nr3d_clients.sim.can_motors import SimMotorBank

    spec = PolicySpec(
        cameras=(CameraSpec("front", 24, 32),),
        state_names=KOCH_JOINTS,
        action_names=KOCH_JOINTS,
        action_kinds=("continuous",) * 6,
        chunk_size=4,
        fps=30.0,
    )
    channel = f"test-real-robot-{id(spec)}"
    motor_bus = can.Bus(interface="virtual", channel=channel)
    bank = SimMotorBank(motor_bus, koch_sim_motor_configs(can_timeout_s=0.0), clock=time.monotonic)
    bank.start()
    bank.update_measurement(np.full(6, 0.1), np.zeros(6), np.zeros(6))
    robot = RealRobot(
        spec, [str(video)], koch_bridge_config(interface="virtual", channel=channel), fov_deg=50.0
    )
    try:
        robot.start()
        obs = robot.observe()
        assert obs.images["front"].shape == (24, 32, 3)
        np.testing.assert_allclose(
            obs.state, np.full(6, 0.1), atol=1e-3
        )  # measured over CAN (16-bit position)
        robot.send_target(np.full(6, 0.15))
        robot.tick()
        assert bank.last_command("shoulder_pan").p > 0.1  # the target reached the motor, step-limited
    finally:
        robot.close()
        bank.stop()
        motor_bus.shutdown()


def test_the_robot_side_never_imports_torch_or_onnxruntime():
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from nr3d_clients import camera, executor, robot\n"
        "from nr3d_clients.sim import evaluate\n"
        "from nr3d_serve.spec import Observation\n"
        "camera.encode_observation(Observation({'a': np.zeros((8, 8, 3), np.uint8)}, np.zeros(2), stamp_ns=1), 'r')\n"
        "print(sorted(m for m in ('torch', 'onnxruntime') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
