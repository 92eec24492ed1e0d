"""drivers.camera sources: the interface, MuJoCo, recordings, live RealSense (without hardware)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from types import SimpleNamespace

import numpy as np
import pytest
from fixtures.realsense_envs import ROOT, make_recording, run

from drivers.camera import SOURCES, CameraSource, EndOfStream, SourceState, open_source, realsense_available
from drivers.camera._align import align_depth_to_color
from drivers.camera.realsense import RealSenseSource
from drivers.camera.recording_source import RecordingSource
from sim.camera_source import MujocoSource
from vscbf_service.errors import CameraError
from vscbf_service.frame import Frame, Intrinsics

K = Intrinsics(8, 6, 10.0, 10.0, 3.5, 2.5)


def tiny_frame(n: int) -> Frame:
    return Frame(
        np.full((6, 8, 3), n, np.uint8), np.full((6, 8), 1.0, np.float32), K, K, 0.001, n / 30, 0.0, n
    )


class Counting(CameraSource):
    """A finite test source of ``n`` frames that logs its life cycle."""

    def __init__(self, n: int):
        super().__init__()
        self.n, self.i, self.log = n, 0, []

    def _open(self):
        self.log.append("open")

    def _start(self):
        self.log.append("start")

    def _read(self, timeout_s):
        if self.i >= self.n:
            raise EndOfStream("done")
        self.i += 1
        return tiny_frame(self.i)

    def _stop(self):
        self.log.append("stop")

    def _close(self):
        self.log.append("close")


# ----------------------------------------------------------------------- interface


def test_life_cycle_and_context_manager():
    src = Counting(3)
    with pytest.raises(CameraError, match="started"):
        src.read()
    with src as s:
        assert s.state is SourceState.STREAMING
        assert [f.frame_number for f in s.frames()] == [1, 2, 3]
        with pytest.raises(EndOfStream):
            s.read()
    assert src.state is SourceState.CLOSED
    assert src.log == ["open", "start", "stop", "close"]
    src.close()  # idempotent
    assert src.log == ["open", "start", "stop", "close"]


def test_frames_is_bounded():
    with Counting(100) as s:
        assert len(list(s.frames(max_frames=4))) == 4
        assert s.latest().frame_number == 5


def test_registry_without_pyrealsense2():
    with pytest.raises(CameraError, match=r"sim\.camera_source\.MujocoSource"):
        open_source("sim")
    if realsense_available():
        pytest.skip("pyrealsense2 is installed here")
    assert "realsense" not in SOURCES
    with pytest.raises(CameraError, match=r"vscbf\[realsense\]"):
        open_source("realsense")
    with pytest.raises(CameraError, match="unknown camera source"):
        open_source("webcam")


# ----------------------------------------------------------------------- MuJoCo


@pytest.fixture(scope="module")
def scene():
    from sim.scene import load_scene

    return load_scene("paper")


def test_mujoco_trajectory_replay(scene):
    q0 = np.array(scene.robot.start_q_rad)
    times = np.array([0.0, 0.1, 0.2])
    q = np.stack([q0 + np.array([0.05 * i, 0, 0, 0, 0, 0.1 * i]) for i in range(3)])
    src = MujocoSource(scene, trajectory=(times, q), width=160, height=120)
    assert src.frame_count == 3
    seen = []
    with src:
        for frame in src.frames():
            seen.append((frame, src.joint_positions_rad))
    assert len(seen) == 3
    for i, (frame, joints) in enumerate(seen):
        assert frame.color.shape == (120, 160, 3) and frame.depth_scale_m == 1.0
        assert frame.device_timestamp_s == pytest.approx(times[i])
        np.testing.assert_allclose(joints, q[i])
        assert np.isfinite(frame.depth_m).any()
    assert not np.array_equal(seen[0][0].color, seen[2][0].color)


def test_mujoco_same_pose_same_picture(scene):
    q0 = np.array(scene.robot.start_q_rad)
    with MujocoSource(scene, trajectory=([0.0, 1.0], [q0, q0]), width=160, height=120) as src:
        a, b = list(src.frames())
    np.testing.assert_array_equal(a.color, b.color)


def test_mujoco_follows_a_robot_driver(scene):
    q0 = np.array(scene.robot.start_q_rad)
    states = iter([SimpleNamespace(q_rad=tuple(q0 + 0.01 * i), timestamp_s=5.0 + i) for i in range(3)])

    class Robot:
        def state(self):
            return next(states)

    with MujocoSource(scene, robot=Robot(), width=80, height=60) as src:
        frames = list(src.frames(max_frames=3))
        assert src.joint_positions_rad == pytest.approx(tuple(q0 + 0.02))
    assert [f.device_timestamp_s for f in frames] == [5.0, 6.0, 7.0]


def test_mujoco_refuses_bad_input(scene):
    with pytest.raises(CameraError, match="exactly one"):
        MujocoSource(scene)
    with pytest.raises(CameraError, match="trajectory"):
        MujocoSource(scene, trajectory=([0.0], [[0.0] * 5]))
    with (
        MujocoSource(scene, joints=lambda: [float("nan")] * 6, width=80, height=60) as src,
        pytest.raises(CameraError, match="finite"),
    ):
        src.read()


# ----------------------------------------------------------------------- recordings


@pytest.fixture(scope="module", params=[("2.57", ".bag", ()), ("2.59", ".db3", ("--color-format", "bgr8"))])
def recording(request, tmp_path_factory):
    version, suffix, options = request.param
    path = tmp_path_factory.mktemp("rec") / f"rec{suffix}"
    return path, make_recording(version, path, "--frames", "4", *options)


def test_recording_source_frames(recording):
    path, expected = recording
    with RecordingSource(path) as src:
        frames = list(src.frames())
    assert [f.frame_number for f in frames] == list(expected["frame_number"])
    units = float(np.float32(expected["depth_units"]))
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(f.color, expected["color"][i])  # RGB whatever was recorded
        assert f.device_timestamp_s == pytest.approx(expected["timestamp_ms"][i] / 1e3)
        assert f.depth_scale_m == pytest.approx(units)
        k = expected["color_intrinsics"]
        assert (f.color_intrinsics.fx, f.color_intrinsics.ppx) == pytest.approx((k[2], k[4]))
        assert f.depth_intrinsics == f.color_intrinsics
        # aligned in software (the streams' intrinsics differ): every depth is a recorded one
        valid = f.depth_m[np.isfinite(f.depth_m)]
        recorded = np.unique(expected["depth"][i][expected["depth"][i] > 0]) * units
        assert valid.size > 0.5 * f.depth_m.size
        assert np.isin(np.rint(valid / units), np.rint(recorded / units)).all()


def test_align_is_identity_for_identical_streams():
    raw = np.arange(48, dtype=np.uint16).reshape(6, 8) * 100
    np.testing.assert_array_equal(align_depth_to_color(raw, 0.001, K, K), raw)


def test_recording_source_errors(tmp_path):
    src = RecordingSource(tmp_path / "none.db3")
    with pytest.raises(CameraError, match=r"none\.db3: no such file"):
        src.open()


# ----------------------------------------------------------------------- live RealSense


class FakeRs:
    """Enough of pyrealsense2 to drive RealSenseSource: a pipeline that drops out on demand."""

    class stream:  # noqa: N801
        depth, color = "depth", "color"

    class format:  # noqa: N801
        z16, rgb8 = "format.z16", "format.rgb8"

    def __init__(self, failures: int):
        self.failures = failures
        self.starts = 0
        self.frame_no = 0
        fake = self

        class Intr:
            width, height, fx, fy, ppx, ppy = 8, 6, 10.0, 10.0, 3.5, 2.5
            model, coeffs = "distortion.brown_conrady", [0.0] * 5

        class VideoFrame:
            def __init__(self, data, n):
                self.data, self.n = data, n
                self.profile = SimpleNamespace(
                    as_video_stream_profile=lambda: SimpleNamespace(get_intrinsics=lambda: Intr()),
                    format=lambda: "format.rgb8",
                )

            def __bool__(self):
                return True

            def get_data(self):
                return self.data

            def get_timestamp(self):
                return 1000.0 * self.n / 30

            def get_frame_number(self):
                return self.n

        class Pipeline:
            def start(self, cfg):
                fake.starts += 1
                device = SimpleNamespace(
                    first_depth_sensor=lambda: SimpleNamespace(get_depth_scale=lambda: 0.001)
                )
                return SimpleNamespace(
                    get_device=lambda: device,
                    get_stream=lambda s: SimpleNamespace(
                        as_video_stream_profile=lambda: SimpleNamespace(get_intrinsics=lambda: Intr())
                    ),
                )

            def wait_for_frames(self, timeout_ms):
                if fake.failures > 0:
                    fake.failures -= 1
                    raise RuntimeError("No device connected")
                fake.frame_no += 1
                n = fake.frame_no
                depth = VideoFrame(np.full((6, 8), 500, np.uint16), n)
                color = VideoFrame(np.full((6, 8, 3), n, np.uint8), n)
                return SimpleNamespace(get_depth_frame=lambda: depth, get_color_frame=lambda: color)

            def poll_for_frames(self):
                return None

            def stop(self):
                pass

        self.pipeline = Pipeline

    def context(self):
        return SimpleNamespace(query_devices=lambda: [object()])

    def config(self):
        return SimpleNamespace(enable_stream=lambda *a: None, enable_device=lambda s: None)

    def align(self, to):
        return SimpleNamespace(process=lambda frames: frames)


def test_realsense_recovers_from_a_usb_drop():
    rs = FakeRs(failures=2)
    with RealSenseSource(rs_module=rs, recovery_wait_s=0.0) as src:
        frame = src.read()
        assert src.recoveries == 0  # reset by the good frame
        assert rs.starts == 3
        assert frame.depth_m[0, 0] == pytest.approx(0.5)
        assert frame.color_intrinsics.fx == 10.0
        assert src.latest().frame_number == 2


def test_realsense_gives_up_after_max_recoveries():
    rs = FakeRs(failures=100)
    with (
        RealSenseSource(rs_module=rs, recovery_wait_s=0.0, max_recoveries=3) as src,
        pytest.raises(CameraError, match="3 restarts"),
    ):
        src.read()
    assert rs.starts == 4


def test_realsense_checks_the_stream_mode():
    with pytest.raises(CameraError, match="fps"):
        RealSenseSource(fps=45)
    with pytest.raises(CameraError, match="848x480"):
        RealSenseSource(1280, 720, 90)
    RealSenseSource(848, 480, 90)


def test_realsense_source_with_real_pyrealsense2(tmp_path):
    path = tmp_path / "rec.bag"
    expected = make_recording("2.57", path, "--frames", "4")
    out = tmp_path / "played.npz"
    run("2.57", "realsense_source_playback.py", path, out, env={"PYTHONPATH": str(ROOT)})
    with np.load(out) as got:
        n = len(got["frame_number"])
        assert n >= 3  # librealsense's syncer may hold back the first set
        first = list(expected["frame_number"]).index(int(got["frame_number"][0]))
        for j in range(n):
            i = first + j
            np.testing.assert_array_equal(got["color"][j], expected["color"][i])
            assert got["timestamp_s"][j] == pytest.approx(expected["timestamp_ms"][i] / 1e3)
        np.testing.assert_allclose(got["intrinsics"], expected["color_intrinsics"], atol=1e-6)
        assert float(got["depth_scale_m"]) == pytest.approx(float(expected["depth_units"]), rel=1e-6)
        assert np.isfinite(got["depth_m"]).mean() > 0.5


def test_mujoco_replays_a_recorded_trajectory(scene, tmp_path):
    from drivers.camera.recorder import BagRecorder

    q0 = np.array(scene.robot.start_q_rad)
    q = np.stack([q0 + np.array([0.04 * i, 0.0, 0.0, 0.0, 0.0, 0.08 * i]) for i in range(3)])
    path = tmp_path / "sim.bag"
    with (
        MujocoSource(scene, trajectory=(np.arange(3) / 30, q), width=160, height=120) as src,
        BagRecorder(path) as rec,
    ):
        originals = []
        for frame in src.frames():
            rec.write(frame, src.joint_positions_rad)
            originals.append(frame)
    with MujocoSource.from_recording(path, scene, width=160, height=120) as replay:
        again = list(replay.frames())
    assert len(again) == 3
    for a, b in zip(originals, again, strict=True):
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
    with pytest.raises(CameraError, match="no joint states"):
        bag = tmp_path / "nojoints.bag"
        with BagRecorder(bag) as rec:
            rec.write(originals[0])
        MujocoSource.from_recording(bag, scene)


def test_ros1_bag_without_frames(tmp_path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    path = tmp_path / "noframes.bag"
    with Writer(path) as writer:
        conn = writer.add_connection("/file_version", "std_msgs/msg/UInt32", typestore=ts)
        writer.write(
            conn, 1, ts.serialize_ros1(ts.types["std_msgs/msg/UInt32"](data=4), "std_msgs/msg/UInt32")
        )
    with pytest.raises(CameraError, match="no depth or colour frames"):
        RecordingSource(path).open()
