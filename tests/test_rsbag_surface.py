"""drivers.camera.rsbag beyond playback, each part against pyrealsense2 itself on the same recordings.

Extrinsics, rs2_deproject_pixel_to_point / rs2_project_point_to_pixel, pointcloud,
colorizer, seek and get_position, camera info, errors as pyrealsense2 raises them,
and the clear refusal of whatever of pyrealsense2 rsbag does not offer.
"""

from __future__ import annotations

import datetime
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from fixtures.realsense_envs import FIXTURES, ROOT, interpreter, make_recording, run

from drivers.camera import rsbag as rs
from drivers.camera._pyrealsense2_names import CLASSES, MODULE
from vscbf_service.errors import CameraError, VscbfError

FRAMES = 8
SEEKS_MS = (0.0, 40.0, 100.0, 133.0, 150.0, 200.0)  # within the ~0.25 s of FRAMES paced pairs
#: (librealsense version that writes and plays it, suffix)
LAYOUTS = {"bag-2.57": ("2.57", ".bag"), "db3-2.59": ("2.59", ".db3")}


def surface(version, path, *options):
    out = path.with_suffix(".surface.npz")
    run(version, "pyrealsense2_surface.py", path, out, *options)
    with np.load(out) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="module", params=sorted(LAYOUTS))
def recorded(request, tmp_path_factory):
    """A paced recording with extrinsics and device info, and what pyrealsense2 makes of it."""
    version, suffix = LAYOUTS[request.param]
    path = tmp_path_factory.mktemp(request.param) / f"rec{suffix}"
    make_recording(version, path, "--frames", str(FRAMES), "--pace", "--device-info", "--baseline-m", "0.015")
    theirs = surface(version, path, "--seek-ms", *map(str, SEEKS_MS))
    return path, theirs


def start(path, real_time=False):
    cfg = rs.config()
    cfg.enable_device_from_file(str(path), repeat_playback=False)
    pipe = rs.pipeline()
    profile = pipe.start(cfg)
    profile.get_device().as_playback().set_real_time(real_time)
    return pipe, profile


def framesets(pipe):
    out = []
    while True:
        ok, fs = pipe.try_wait_for_frames(1000)
        if not ok:
            return out
        out.append(fs)


# ----------------------------------------------------------------------- extrinsics


def test_extrinsics_between_depth_and_colour(recorded):
    path, theirs = recorded
    pipe, profile = start(path)
    depth, color = profile.get_stream(rs.stream.depth), profile.get_stream(rs.stream.color)
    for name, a, b in (("d2c", depth, color), ("c2d", color, depth)):
        e = a.get_extrinsics_to(b)
        assert len(e.rotation) == 9 and len(e.translation) == 3
        np.testing.assert_allclose(
            [*e.rotation, *e.translation], theirs[f"extrinsics_{name}"], rtol=0, atol=2e-7
        )
    same = depth.get_extrinsics_to(depth)
    assert same.rotation == [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] and same.translation == [0.0] * 3
    pipe.stop()


def test_extrinsics_not_recorded_raise_as_in_pyrealsense2(tmp_path):
    path = tmp_path / "plain.bag"
    make_recording("2.57", path, "--frames", "2")
    theirs = surface("2.57", path)
    assert theirs["extrinsics_d2c_error"] == "Requested extrinsics are not available!"
    pipe, profile = start(path)
    with pytest.raises(RuntimeError, match=r"^Requested extrinsics are not available!$"):
        profile.get_stream(rs.stream.depth).get_extrinsics_to(profile.get_stream(rs.stream.color))
    pipe.stop()


# ----------------------------------------------------------------------- projection


def our_intrinsics(row, model):
    k = rs.intrinsics()
    k.width, k.height, k.fx, k.fy, k.ppx, k.ppy = int(row[0]), int(row[1]), *map(float, row[2:6])
    k.coeffs = [float(c) for c in row[6:11]]
    k.model = getattr(rs.distortion, model)
    return k


@pytest.mark.parametrize(
    "model",
    ["recorded-depth", "recorded-color", "none", "modified_brown_conrady", "inverse_brown_conrady",
     "brown_conrady", "ftheta", "kannala_brandt4"],
)  # fmt: skip
def test_deproject_and_project_as_pyrealsense2(recorded, model):
    """The D435i's models (depth Brown-Conrady, colour inverse Brown-Conrady) and the others."""
    _path, theirs = recorded
    if model.startswith("recorded-"):
        label = model.split("-")[1]
        k = our_intrinsics(
            theirs[f"geometry_{label}_intrinsics"], str(theirs[f"geometry_{label}_model"]).split(".")[-1]
        )
        assert k.model is (
            rs.distortion.brown_conrady if label == "depth" else rs.distortion.inverse_brown_conrady
        )
    else:
        label = model
        k = our_intrinsics(theirs[f"geometry_{label}_intrinsics"], model)
    pixels, depths, points = theirs["geometry_pixels"], theirs["geometry_depths"], theirs["geometry_points"]
    ours_dep = np.array(
        [
            rs.rs2_deproject_pixel_to_point(k, [float(a), float(b)], float(d))
            for (a, b), d in zip(pixels, depths, strict=True)
        ]
    )
    ours_proj = np.array([rs.rs2_project_point_to_pixel(k, [float(c) for c in p]) for p in points])
    want_dep, want_proj = theirs[f"geometry_{label}_deproject"], theirs[f"geometry_{label}_project"]
    # float32 as librealsense computes; its trigonometry is in double (ftheta, Kannala-Brandt)
    tol = 1e-6 if model in ("ftheta", "kannala_brandt4") else 0
    np.testing.assert_allclose(ours_dep, want_dep, rtol=tol, atol=tol)
    np.testing.assert_allclose(ours_proj, want_proj, rtol=tol, atol=tol * 1e3)
    assert np.ptp(ours_proj[:, 0]) > 100  # the grid is not degenerate


# ----------------------------------------------------------------------- pointcloud and colorizer


def test_pointcloud_vertices_and_texture_as_pyrealsense2(recorded):
    """map_to(colour), calculate(depth): vertices, texture coordinates, the occlusion scan."""
    path, theirs = recorded
    pipe, _ = start(path)
    pc = rs.pointcloud()
    ours = {}
    for fs in framesets(pipe):
        pc.map_to(fs.get_color_frame())
        cloud = pc.calculate(fs.get_depth_frame())
        v = np.asanyarray(cloud.get_vertices()).view(np.float32).reshape(-1, 3)
        t = np.asanyarray(cloud.get_texture_coordinates()).view(np.float32).reshape(-1, 2)
        assert cloud.size() == len(v) == len(t)
        np.testing.assert_array_equal(cloud.get_vertices(2), v)
        ours[fs.get_depth_frame().get_frame_number()] = (v, t)
    pipe.stop()
    compared = 0
    for j, number in enumerate(theirs["cloud_frame_number"]):
        v, t = ours[int(number)]
        want_v, want_t = theirs["cloud_vertices"][j], theirs["cloud_texture"][j]
        np.testing.assert_array_equal(v, want_v)
        np.testing.assert_allclose(t, want_t, rtol=0, atol=1e-6)
        compared += 1
    assert compared >= FRAMES - 2  # pyrealsense2's syncer may drop a set at the start
    occluded = (theirs["cloud_vertices"][0][:, 2] == 0).sum()
    raw_zero = (start_and_first_depth(path) == 0).sum()
    assert occluded > raw_zero  # the occlusion scan zeroed points here: it was exercised


@pytest.mark.parametrize("colour", ["brown_conrady", "pinhole"])
def test_pointcloud_texture_for_other_colour_models_as_pyrealsense2(tmp_path, colour):
    """Texture coordinates when the colour stream is Brown-Conrady or undistorted (SSE's other branches)."""
    path = tmp_path / "rec.bag"
    model = ["--pinhole-color"] if colour == "pinhole" else ["--color-model", colour]
    size = ["--width", "160", "--height", "120"]
    make_recording("2.57", path, "--frames", "3", *size, "--baseline-m", "0.015", *model)
    theirs = surface("2.57", path)
    pipe, profile = start(path)
    want = "none" if colour == "pinhole" else colour
    assert profile.get_stream(rs.stream.color).as_video_stream_profile().intrinsics.model is getattr(
        rs.distortion, want
    )
    pc = rs.pointcloud()
    ours = {}
    for fs in framesets(pipe):
        pc.map_to(fs.get_color_frame())
        cloud = pc.calculate(fs.get_depth_frame())
        ours[fs.get_depth_frame().get_frame_number()] = (
            cloud.get_vertices(2), cloud.get_texture_coordinates(2)
        )
    pipe.stop()
    assert len(theirs["cloud_frame_number"]) >= 1
    for j, number in enumerate(theirs["cloud_frame_number"]):
        v, t = ours[int(number)]
        np.testing.assert_array_equal(v, theirs["cloud_vertices"][j])
        np.testing.assert_allclose(t, theirs["cloud_texture"][j], rtol=0, atol=1e-6)


def start_and_first_depth(path):
    pipe, _ = start(path)
    raw = np.asanyarray(pipe.wait_for_frames().get_depth_frame().get_data()).copy()
    pipe.stop()
    return raw


def test_pointcloud_without_map_to_has_zero_texture(recorded):
    path, _theirs = recorded
    pipe, _ = start(path)
    cloud = rs.pointcloud().calculate(pipe.wait_for_frames().get_depth_frame())
    pipe.stop()
    assert not np.asanyarray(cloud.get_texture_coordinates()).view(np.float32).any()


def test_colorizer_defaults_as_pyrealsense2(recorded):
    path, theirs = recorded
    pipe, _ = start(path)
    col = rs.colorizer()
    ours = {}
    for fs in framesets(pipe):
        depth = fs.get_depth_frame()
        out = col.colorize(depth)
        assert out.get_profile().format() is rs.format.rgb8 and not out.is_depth_frame()
        ours[depth.get_frame_number()] = np.asanyarray(out.get_data())
    pipe.stop()
    for j, number in enumerate(theirs["cloud_frame_number"]):
        np.testing.assert_array_equal(ours[int(number)], theirs["colorized"][j])
    assert col.get_option(rs.option.histogram_equalization_enabled) == 1.0
    assert col.get_option(rs.option.color_scheme) == 0.0
    with pytest.raises(rs.UnsupportedFeature, match="set_option"):
        col.set_option(rs.option.color_scheme, 2)


# ----------------------------------------------------------------------- seek, position, info


def frame_times(path):
    rec = rs.open_recording(path)
    times = {}
    for raw in rec.frames():
        times.setdefault(raw.frame_number, []).append(raw.time_ns)
    rec.close()
    return times


def test_seek_and_get_position(recorded):
    """After seek(T) the next frames are the first at or after T; get_position() is T, then moves on."""
    path, _theirs = recorded
    times = frame_times(path)
    pipe, profile = start(path)
    playback = profile.get_device().as_playback()
    assert playback.current_status() is rs.playback_status.playing
    everything = {fs.get_frame_number(): fs for fs in framesets(pipe)}
    assert playback.current_status() is rs.playback_status.stopped
    for t_ms in SEEKS_MS:
        playback.seek(datetime.timedelta(milliseconds=t_ms))
        assert playback.get_position() == round(t_ms * 1e6)
        fs = pipe.wait_for_frames(1000)
        number = fs.get_frame_number()
        assert number == min(n for n, ts in times.items() if min(ts) >= t_ms * 1e6)
        assert playback.get_position() == max(f.raw.time_ns for f in fs)
        np.testing.assert_array_equal(
            np.asanyarray(fs.get_depth_frame().get_data()),
            np.asanyarray(everything[number].get_depth_frame().get_data()),
        )
    playback.seek(playback.get_duration() + datetime.timedelta(seconds=1))  # past the end: nothing more
    with pytest.raises(rs.EndOfRecording):
        pipe.wait_for_frames(100)
    pipe.stop()


def test_paused_seek_as_pyrealsense2(recorded):
    """A paused seek(T): get_position() is T and the picture is each stream's last frame at or before T.

    pyrealsense2 does this on its reader thread, which races the caller: in some runs
    a frameset queued before the seek comes first (in one CI run, 3 of the 6 seeks). So
    ours must follow librealsense's rule on every seek, and each of pyrealsense2's answers
    must be the rule's or one of the frames queued at the start, before the seek.
    """
    path, theirs = recorded
    times = frame_times(path)
    queued_at_start = sorted(times, key=lambda n: max(times[n]))[:3]
    agree = 0
    for t_ms, position, their_number in zip(
        SEEKS_MS, theirs["seek_position_ns"], theirs["seek_frame_number"], strict=True
    ):
        pipe, profile = start(path)
        playback = profile.get_device().as_playback()
        playback.pause()
        playback.seek(datetime.timedelta(milliseconds=t_ms))
        assert playback.get_position() == round(t_ms * 1e6)
        if path.suffix == ".bag":  # pyrealsense2 2.59's .db3 reader lands anywhere (see the report)
            assert int(position) == round(t_ms * 1e6)
        playback.resume()
        number = pipe.wait_for_frames(1000).get_frame_number()
        before = [n for n, ts in times.items() if max(ts) <= t_ms * 1e6]
        want = max(before) if before else min(times)
        assert number == want
        agree += number == int(their_number)
        if path.suffix == ".bag":
            assert int(their_number) in (number, *queued_at_start), (t_ms, number, int(their_number))
        pipe.stop()
    if path.suffix == ".bag":
        assert agree >= 1, (agree, list(theirs["seek_frame_number"]))


def test_device_and_sensor_info(recorded):
    path, theirs = recorded
    pipe, profile = start(path)
    device = profile.get_device()
    assert [device.get_info(rs.camera_info.name), device.get_info(rs.camera_info.product_line)] == list(
        theirs["device_info"]
    )
    assert [s.get_info(rs.camera_info.name) for s in device.sensors] == list(theirs["sensor_names"])
    assert device.first_depth_sensor().get_depth_scale() == pytest.approx(1e-4, rel=1e-6)
    assert not device.supports(rs.camera_info.firmware_version)
    with pytest.raises(RuntimeError, match="not supported by the device"):
        device.get_info(rs.camera_info.firmware_version)
    pipe.stop()


def test_resolve_and_enable_stream_as_pyrealsense2(tmp_path):
    """config.resolve before start; enable_stream that the recording cannot satisfy fails in both."""
    path = tmp_path / "rec.bag"
    make_recording("2.57", path, "--frames", "3", "--device-info")
    theirs = pyrealsense2_errors("2.57", f"{path}@15", f"{path}@30")
    assert theirs[f"{path}@15"] == "RuntimeError: Couldn't resolve requests"
    cfg = rs.config()
    cfg.enable_device_from_file(str(path), repeat_playback=False)
    profile = cfg.resolve(rs.pipeline_wrapper(rs.pipeline()))
    assert profile.get_device().get_info(rs.camera_info.product_line) == "D400"
    assert cfg.can_resolve(rs.pipeline_wrapper(rs.pipeline()))
    cfg.enable_stream(rs.stream.depth, rs.format.z16, 15)
    assert not cfg.can_resolve(rs.pipeline_wrapper(rs.pipeline()))
    with pytest.raises(
        RuntimeError, match="Couldn't resolve requests: no recorded stream is depth z16 15 fps"
    ):
        rs.pipeline().start(cfg)
    for args in (
        (rs.format.z16, 30),
        (0, rs.format.z16, 30),
        (64, 48, rs.format.z16, 30),
        (0, 64, 48, rs.format.z16, 30),
    ):
        cfg = rs.config()
        cfg.enable_device_from_file(str(path), repeat_playback=False)
        cfg.enable_stream(rs.stream.depth, *args)
        pipe = rs.pipeline()
        assert [p.stream_type() for p in pipe.start(cfg).get_streams()] == [rs.stream.depth]
        pipe.stop()


# ----------------------------------------------------------------------- errors


def pyrealsense2_errors(version, *specs):
    python = interpreter(version)
    result = subprocess.run(
        [str(python), str(FIXTURES / "pyrealsense2_errors.py"), *map(str, specs)],
        capture_output=True, text=True, timeout=120, cwd=FIXTURES, check=True,
    )  # fmt: skip
    return json.loads(result.stdout)


def play_to_end(path):
    cfg = rs.config()
    cfg.enable_device_from_file(str(path), repeat_playback=False)
    pipe = rs.pipeline()
    pipe.start(cfg).get_device().as_playback().set_real_time(False)
    try:
        while True:
            pipe.wait_for_frames(1000)
    finally:
        pipe.stop()


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    good = d / "good.bag"
    make_recording("2.57", good, "--frames", "3")
    (d / "empty.bag").write_bytes(b"")
    (d / "junk.bag").write_bytes(b"this is no bag at all" * 5)
    (d / "cut.bag").write_bytes(good.read_bytes()[:20000])
    make_recording("2.57", d / "noframes.bag", "--frames", "0")
    make_recording("2.59", d / "noframes.db3", "--frames", "0")
    return d


def test_bad_files_raise_runtime_errors_as_pyrealsense2(bad_files):
    """Code written for pyrealsense2 catches rsbag's errors where it caught pyrealsense2's."""
    names = ["missing.bag", "empty.bag", "junk.bag", "cut.bag", "noframes.bag"]
    theirs = pyrealsense2_errors("2.57", *(bad_files / n for n in names))
    theirs.update(pyrealsense2_errors("2.59", bad_files / "noframes.db3"))
    for name in [*names, "noframes.db3"]:
        path = bad_files / name
        assert theirs[str(path)].startswith("RuntimeError: "), theirs[str(path)]
        with pytest.raises(RuntimeError) as info:
            play_to_end(path)
        assert isinstance(info.value, rs.RecordingError) and isinstance(info.value, VscbfError)
        assert not isinstance(info.value, rs.EndOfRecording)
        assert str(path) in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(rs.RecordingError, match=r"stream Depth_0 is recorded .* but has no frames"):
        play_to_end(bad_files / "noframes.db3")


def test_end_of_a_good_file_is_a_runtime_error_in_both(bad_files):
    theirs = pyrealsense2_errors("2.57", bad_files / "good.bag")
    assert theirs[str(bad_files / "good.bag")].startswith("RuntimeError: Frame didn't arrive")
    with pytest.raises(rs.EndOfRecording):
        play_to_end(bad_files / "good.bag")


def vscbf_replay(path, timeout_s=60):
    return subprocess.run(
        [sys.executable, "-m", "vscbf_service.cli", "replay", str(path)],
        capture_output=True, text=True, timeout=timeout_s, cwd=ROOT,
        env={**os.environ, "MUJOCO_GL": "egl"}, check=False,
    )  # fmt: skip


def test_replay_refuses_a_fifo_at_once(tmp_path):
    import threading

    fifo = tmp_path / "rec.bag"
    os.mkfifo(fifo)

    def unblock():  # should open() block on the FIFO, a writer that closes at once ends it: no hang
        if not refused.wait(5.0):
            with open(fifo, "wb"):
                pass

    refused = threading.Event()
    writer = threading.Thread(target=unblock, daemon=True)
    writer.start()
    try:
        with pytest.raises(rs.RecordingError, match=r"not a regular file \(a FIFO\)"):
            rs.open_recording(fifo)
    finally:
        refused.set()
        writer.join(10)
    with pytest.raises(CameraError, match="not a regular file"):
        rs.open_recording(tmp_path)  # a directory
    result = vscbf_replay(fifo)  # would block in open() until killed, before
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"vscbf: error: {fifo}: not a regular file (a FIFO): a recording is a .bag or .db3 file"
    ]


@pytest.mark.parametrize("name", ["noframes.bag", "noframes.db3"])
def test_replay_of_a_stream_without_frames_is_an_error(bad_files, name):
    result = vscbf_replay(bad_files / name)
    assert result.returncode == 2, result.stdout
    (line,) = result.stderr.strip().splitlines()
    assert "stream Depth_0 is recorded" in line and "has no frames" in line
    assert "0 frames" not in result.stdout


def test_db3_with_one_stream_emptied(tmp_path):
    import sqlite3

    path = tmp_path / "rec.db3"
    make_recording("2.59", path, "--frames", "3")
    with sqlite3.connect(path) as con:
        con.execute(
            "DELETE FROM messages WHERE topic_id IN "
            "(SELECT id FROM topics WHERE name LIKE '%Color_0/image/data%')"
        )
    with pytest.raises(rs.RecordingError, match=r"stream Color_0 is recorded .* but has no frames"):
        rs.open_recording(path)


# ----------------------------------------------------------------------- what rsbag does not offer


def test_name_lists_are_pyrealsense2s(tmp_path):
    """The lists rsbag refuses from are pyrealsense2 2.59's own public names."""
    script = (
        "import json, pyrealsense2 as rs\n"
        f"classes = {sorted(CLASSES)!r}\n"
        "print(json.dumps({'MODULE': sorted(n for n in dir(rs) if not n.startswith('_')),\n"
        "  **{c: sorted(n for n in dir(getattr(rs, c)) if not n.startswith('_')) for c in classes}}))\n"
    )
    out = subprocess.run(
        [str(interpreter("2.59")), "-c", script], capture_output=True, text=True, timeout=120, check=True
    ).stdout
    live = json.loads(out)
    assert set(live.pop("MODULE")) == MODULE
    assert {c: set(n) for c, n in live.items()} == {c: set(n) for c, n in CLASSES.items()}


def test_what_rsbag_lacks_is_refused_by_name(recorded):
    path, _ = recorded
    for name in sorted(MODULE):
        try:
            getattr(rs, name)
        except rs.UnsupportedFeature as error:
            assert f"rs.{name}" in str(error) and isinstance(error, NotImplementedError)
    pipe, profile = start(path)
    fs = pipe.wait_for_frames()
    depth = fs.get_depth_frame()
    pc = rs.pointcloud()
    pc.map_to(fs.get_color_frame())
    device = profile.get_device()
    objects = {
        "pipeline": pipe, "config": rs.config(), "pipeline_profile": profile, "playback": device,
        "device": device, "sensor": device.first_color_sensor(), "depth_sensor": device.first_depth_sensor(),
        "stream_profile": depth.profile, "video_stream_profile": depth.profile, "frame": fs.get_color_frame(),
        "video_frame": fs.get_color_frame(), "depth_frame": depth, "composite_frame": fs,
        "points": pc.calculate(depth), "pointcloud": pc, "colorizer": rs.colorizer(),
        "align": rs.align(rs.stream.color), "intrinsics": depth.profile.intrinsics,
        "extrinsics": rs.extrinsics(), "pipeline_wrapper": rs.pipeline_wrapper(pipe),
    }  # fmt: skip
    refused = offered = 0
    for cls, obj in objects.items():
        for name in sorted(CLASSES[cls]):
            try:
                getattr(obj, name)
                offered += 1
            except rs.UnsupportedFeature as error:
                assert name in str(error) and "rsbag does not offer pyrealsense2's" in str(error)
                refused += 1
    pipe.stop()
    assert offered > 100 and refused > 100
    with pytest.raises(rs.UnsupportedFeature, match=r"rs\.hole_filling_filter"):
        rs.hole_filling_filter()
    with pytest.raises(rs.UnsupportedFeature, match=r"frame\.get_frame_metadata"):
        fs.get_color_frame().get_frame_metadata(0)
    with pytest.raises(AttributeError):
        rs.not_a_pyrealsense2_name  # noqa: B018 - names pyrealsense2 lacks stay AttributeErrors
