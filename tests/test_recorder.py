"""drivers.camera.recorder: our .bag is read back by rsbag and played back by pyrealsense2 2.57."""

from __future__ import annotations

import os

import numpy as np
import pytest
from fixtures.realsense_envs import play_with_pyrealsense2

from drivers.camera import rsbag as rs
from drivers.camera.recorder import JOINT_STATES_TOPIC, BagRecorder, raw_depth
from drivers.camera.recording_source import RecordingSource
from vscbf_service.errors import CameraError
from vscbf_service.frame import DistortionModel, Frame, Intrinsics, depth_from_raw

W, H, N = 64, 48, 4
UNITS = float(np.float32(0.001))
K = Intrinsics(W, H, 50.5, 51.25, 31.5, 23.75, DistortionModel.BROWN_CONRADY, (0.01, 0.02, 0.0, 0.0, 0.001))


def synthetic(i, rng):
    raw = rng.integers(0, 6000, (H, W)).astype(np.uint16)
    color = rng.integers(0, 256, (H, W, 3)).astype(np.uint8)
    frame = Frame(color, depth_from_raw(raw, UNITS), K, K, UNITS, 10.0 + i / 30, 100.0 + i, 7 + i)
    q = tuple(0.1 * i + 0.01 * j for j in range(6))
    return frame, raw, q


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "ours.bag"
    rng = np.random.default_rng(1)
    items = [synthetic(i, rng) for i in range(N)]
    with BagRecorder(path, depth_units_m=UNITS) as rec:
        for frame, _raw, q in items:
            rec.write(frame, q)
    return path, items


def test_raw_depth_round_trip():
    raw = np.array([[0, 1, 500], [65535, 1234, 0]], dtype=np.uint16)
    back = raw_depth(depth_from_raw(raw, UNITS), UNITS)
    np.testing.assert_array_equal(back, raw)


def test_rsbag_reads_our_bag(recorded):
    path, items = recorded
    cfg = rs.config()
    cfg.enable_device_from_file(path, repeat_playback=False)
    pipe = rs.pipeline()
    profile = pipe.start(cfg)
    profile.get_device().set_real_time(False)
    k = profile.get_stream(rs.stream.color).as_video_stream_profile().intrinsics
    assert (k.width, k.height, k.fx, k.fy, k.ppx, k.ppy) == (W, H, K.fx, K.fy, K.ppx, K.ppy)
    assert k.model is rs.distortion.brown_conrady
    np.testing.assert_allclose(k.coeffs, K.coeffs, atol=1e-7)
    for frame, raw, _q in items:
        fs = pipe.wait_for_frames(1000)
        np.testing.assert_array_equal(np.asanyarray(fs.get_color_frame().get_data()), frame.color)
        depth = fs.get_depth_frame()
        assert np.max(np.abs(np.asanyarray(depth.get_data()).astype(int) - raw)) <= 1
        assert depth.get_frame_number() == frame.frame_number
        assert depth.get_timestamp() == pytest.approx(frame.device_timestamp_s * 1e3, abs=1e-3)
        assert depth.get_units() == pytest.approx(UNITS, rel=1e-7)
    with pytest.raises(RuntimeError):
        pipe.wait_for_frames(100)
    pipe.stop()


def test_joint_states_come_back(recorded):
    path, items = recorded
    rec = rs.open_recording(path)
    states = rec.joint_states(JOINT_STATES_TOPIC)
    rec.close()
    np.testing.assert_allclose([q for _t, q in states], [q for _f, _r, q in items], rtol=0, atol=1e-12)
    with RecordingSource(path) as source:
        got = [(f.frame_number, source.joint_positions_rad) for f in source.frames()]
    assert [n for n, _ in got] == [f.frame_number for f, _r, _q in items]
    for (_n, q), (_f, _r, want) in zip(got, items, strict=True):
        assert q == pytest.approx(want)


def test_pyrealsense2_plays_our_bag(recorded):
    path, items = recorded
    played = play_with_pyrealsense2(path, "2.57")
    assert len(played["depth"]) == N
    for i, (frame, raw, _q) in enumerate(items):
        np.testing.assert_array_equal(played["color"][i], frame.color)
        assert np.max(np.abs(played["depth"][i].astype(int) - raw)) <= 1
        assert tuple(played["frame_number"][i]) == (frame.frame_number, frame.frame_number)
        assert played["timestamp_ms"][i][0] == pytest.approx(frame.device_timestamp_s * 1e3, abs=1e-3)
    assert float(played["depth_units"]) == pytest.approx(UNITS, rel=1e-7)
    np.testing.assert_allclose(
        played["color_intrinsics"], [W, H, K.fx, K.fy, K.ppx, K.ppy, *K.coeffs], rtol=0, atol=1e-6
    )
    assert "brown_conrady" in str(played["color_model"])


def test_recorder_refuses_existing_file_and_writes_nothing_when_empty(tmp_path):
    path = tmp_path / "x.bag"
    path.write_bytes(b"keep me")
    with pytest.raises(CameraError, match="exists"):
        BagRecorder(path)
    assert path.read_bytes() == b"keep me"
    empty = tmp_path / "empty.bag"
    with pytest.raises(CameraError, match="no frames"), BagRecorder(empty):
        pass
    assert not empty.exists()
    assert not list(tmp_path.glob(".*part"))


def test_recorder_drops_the_file_on_error(tmp_path):
    path = tmp_path / "boom.bag"
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="boom"), BagRecorder(path) as rec:
        rec.write(synthetic(0, rng)[0])
        raise ValueError("boom")
    assert not path.exists()


def test_recorder_refuses_changing_intrinsics(tmp_path):
    rng = np.random.default_rng(0)
    frame, _, _ = synthetic(0, rng)
    k2 = Intrinsics(W, H, 60.0, 60.0, 31.5, 23.75)
    other = Frame(frame.color.copy(), frame.depth_m.copy(), k2, k2, UNITS, 11.0, 1.0, 9)
    rec = BagRecorder(tmp_path / "k.bag")
    rec.write(frame)
    with pytest.raises(CameraError, match="intrinsics"):
        rec.write(other)
    rec.abort()


def test_cli_record_sim_then_replay(tmp_path, capsys):
    os.environ.setdefault("MUJOCO_GL", "egl")
    from vscbf_service.cli.recordings import main

    out = tmp_path / "sim.bag"
    assert main(["record", "--source", "sim", "--out", str(out), "--frames", "3"]) == 0
    assert "recorded 3 frames" in capsys.readouterr().out
    plots = tmp_path / "plots"
    assert main(["replay", str(out), "--plot", str(plots)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 and lines[-1].startswith("3 frames")
    assert "target 0 OK" in lines[0] and "markers [" in lines[0] and " q [" in lines[0]
    assert "obstacle 2" in lines[0] and "depth " in lines[0]
    assert len(list(plots.glob("*.png"))) == 3
    # a recording re-recorded is the same frames
    again = tmp_path / "again.bag"
    assert main(["record", "--source", str(out), "--out", str(again)]) == 0
    with RecordingSource(out) as a, RecordingSource(again) as b:
        for fa, fb in zip(a.frames(), b.frames(), strict=True):
            np.testing.assert_array_equal(fa.color, fb.color)
            np.testing.assert_allclose(fa.depth_m, fb.depth_m, atol=1.5e-4, equal_nan=True)


def test_cli_errors_are_clear(tmp_path, capsys):
    from vscbf_service.cli.recordings import main

    assert main(["replay", str(tmp_path / "missing.bag")]) == 1
    assert "missing.bag: no such file" in capsys.readouterr().err
    assert main(["record", "--source", "sim", "--out", str(tmp_path / "x.mp4")]) == 1
    assert ".bag" in capsys.readouterr().err


@pytest.mark.parametrize(("version", "suffix"), [("2.57", ".bag"), ("2.59", ".db3")])
def test_cli_replays_and_rerecords_librealsense_files(tmp_path, capsys, version, suffix):
    from fixtures.realsense_envs import make_recording

    from vscbf_service.cli.recordings import main

    path = tmp_path / f"lrs{suffix}"
    expected = make_recording(version, path, "--frames", "3")
    assert main(["replay", str(path)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [int(line.split()[1]) for line in lines[:-1]] == list(expected["frame_number"])
    assert all("markers []" in line and "depth " in line for line in lines[:-1])
    out = tmp_path / "again.bag"
    assert main(["record", "--source", str(path), "--out", str(out)]) == 0
    played = play_with_pyrealsense2(out, "2.57")
    np.testing.assert_array_equal(played["color"], expected["color"])
    assert [int(n) for n, _ in played["frame_number"]] == list(expected["frame_number"])
