"""drivers.camera.rsbag: recordings made by librealsense itself, read back without it."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest
from fixtures.realsense_envs import make_recording, play_with_pyrealsense2

from drivers.camera import rsbag as rs
from vscbf_service.errors import CameraError

FRAMES = 5

# (librealsense version, file suffix, options)
RECORDINGS = {
    "bag-2.57": ("2.57", ".bag", ()),
    "bag-2.57-bgr8": ("2.57", ".bag", ("--color-format", "bgr8")),
    "db3-2.59-png": ("2.59", ".db3", ()),
    "db3-2.59-png-bgr8": ("2.59", ".db3", ("--color-format", "bgr8")),
    "db3-2.59-raw": ("2.59", ".db3", ("--no-compression",)),
}


@pytest.fixture(scope="module", params=sorted(RECORDINGS))
def recording(request, tmp_path_factory):
    version, suffix, options = RECORDINGS[request.param]
    path = tmp_path_factory.mktemp(request.param) / f"rec{suffix}"
    expected = make_recording(version, path, "--frames", str(FRAMES), *options)
    return path, expected, options


def play(path, repeat=False, real_time=False):
    cfg = rs.config()
    cfg.enable_device_from_file(str(path), repeat_playback=repeat)
    pipe = rs.pipeline()
    profile = pipe.start(cfg)
    profile.get_device().as_playback().set_real_time(real_time)
    return pipe, profile


def drain(pipe, limit=100):
    out = []
    for _ in range(limit):
        try:
            out.append(pipe.wait_for_frames(1000))
        except rs.EndOfRecording:  # a RecordingError (a RuntimeError too) for a bad file goes on up
            return out
    raise AssertionError("playback did not end")


def test_frames_read_back_exactly(recording):
    path, expected, options = recording
    pipe, _profile = play(path)
    sets = drain(pipe)
    pipe.stop()
    assert len(sets) == FRAMES
    bgr = "bgr8" in options
    for i, fs in enumerate(sets):
        depth, color = fs.get_depth_frame(), fs.get_color_frame()
        raw = np.asanyarray(depth.get_data())
        assert raw.dtype == np.uint16 and raw.shape == expected["depth"][i].shape
        assert np.max(np.abs(raw.astype(int) - expected["depth"][i].astype(int))) <= 1
        pixels = np.asanyarray(color.get_data())
        want = expected["color"][i][..., ::-1] if bgr else expected["color"][i]
        np.testing.assert_array_equal(pixels, want)
        assert color.profile.format() is (rs.format.bgr8 if bgr else rs.format.rgb8)
        assert depth.get_frame_number() == color.get_frame_number() == expected["frame_number"][i]
        assert depth.get_timestamp() == pytest.approx(expected["timestamp_ms"][i], abs=1e-3)
        assert depth.get_units() == pytest.approx(float(np.float32(expected["depth_units"])), rel=1e-6)
        x, y = 5, 3
        assert depth.get_distance(x, y) == pytest.approx(raw[y, x] * depth.get_units())


def test_intrinsics_and_units_as_recorded(recording):
    path, expected, _options = recording
    pipe, profile = play(path)
    for s, key, model in (
        (rs.stream.depth, "depth_intrinsics", rs.distortion.brown_conrady),
        (rs.stream.color, "color_intrinsics", rs.distortion.inverse_brown_conrady),
    ):
        k = profile.get_stream(s).as_video_stream_profile().intrinsics
        want = expected[key]
        assert (k.width, k.height) == (int(want[0]), int(want[1]))
        np.testing.assert_allclose([k.fx, k.fy, k.ppx, k.ppy], want[2:6], rtol=0, atol=1e-6)
        np.testing.assert_allclose(k.coeffs, want[6:11], rtol=0, atol=1e-7)
        assert k.model is model
    fs = pipe.wait_for_frames(1000)
    k = fs.get_color_frame().profile.as_video_stream_profile().intrinsics
    assert k.width == int(expected["color_intrinsics"][0])
    scale = profile.get_device().first_depth_sensor().get_depth_scale()
    assert scale == pytest.approx(float(expected["depth_units"]), rel=1e-6)
    pipe.stop()


def test_end_of_file_raises_runtime_error_and_repeat_loops(recording):
    path, expected, _options = recording
    pipe, _ = play(path)
    drain(pipe)
    with pytest.raises(RuntimeError, match="end of recording"):
        pipe.wait_for_frames(100)
    ok, _fs = pipe.try_wait_for_frames(100)
    assert not ok
    pipe.stop()
    pipe, _ = play(path, repeat=True)
    numbers = [pipe.wait_for_frames(1000).get_frame_number() for _ in range(2 * FRAMES + 1)]
    pipe.stop()
    first = list(expected["frame_number"])
    assert numbers == first + first + first[:1]


def test_real_time_playback_delivers_every_frame(recording):
    path, _expected, _options = recording
    pipe, profile = play(path, real_time=True)
    assert profile.get_device().is_real_time()
    assert len(drain(pipe)) == FRAMES
    pipe.stop()


def test_enable_one_stream(recording):
    path, _expected, _options = recording
    cfg = rs.config()
    cfg.enable_device_from_file(str(path), repeat_playback=False)
    cfg.enable_stream(rs.stream.color)
    pipe = rs.pipeline()
    profile = pipe.start(cfg)
    assert [p.stream_type() for p in profile.get_streams()] == [rs.stream.color]
    fs = pipe.wait_for_frames(1000)
    assert fs.get_depth_frame() is None and fs.get_color_frame() is not None
    pipe.stop()


# ----------------------------------------------------------------------- bad files


def read_all(path):
    pipe, _ = play(path)
    try:
        drain(pipe)
    finally:
        pipe.stop()


def assert_clear_error(path, match):
    with pytest.raises(CameraError, match=match) as info:
        read_all(path)
    assert str(path) in str(info.value)
    assert isinstance(info.value, RuntimeError)  # as pyrealsense2 raises for a file it cannot play
    assert not isinstance(info.value, rs.EndOfRecording)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bag") / "rec.bag"
    make_recording("2.57", path, "--frames", "3")
    return path


@pytest.fixture(scope="module")
def db3(tmp_path_factory):
    path = tmp_path_factory.mktemp("db3") / "rec.db3"
    make_recording("2.59", path, "--frames", "3")
    return path


def test_missing_and_empty_files(tmp_path):
    assert_clear_error(tmp_path / "nope.bag", "no such file")
    for name in ("empty.bag", "empty.db3"):
        (tmp_path / name).write_bytes(b"")
        assert_clear_error(tmp_path / name, "empty")


def test_not_a_recording(tmp_path):
    path = tmp_path / "junk.bag"
    path.write_bytes(b"hello, this is not a bag" * 10)
    assert_clear_error(path, "not a RealSense recording")


@pytest.mark.parametrize("keep", [0.02, 0.3, 0.6, 0.95])
def test_truncated_bag(bag, tmp_path, keep):
    data = bag.read_bytes()
    path = tmp_path / "cut.bag"
    path.write_bytes(data[: int(len(data) * keep)])
    assert_clear_error(path, "bag")


@pytest.mark.parametrize("seed", range(4))
def test_corrupt_bag(bag, tmp_path, seed):
    data = bytearray(bag.read_bytes())
    rng = np.random.default_rng(seed)
    start = len(data) // 3
    data[start : start + 4000] = rng.integers(0, 256, 4000, dtype=np.uint8).tobytes()
    path = tmp_path / "bad.bag"
    path.write_bytes(bytes(data))
    try:
        read_all(path)
    except CameraError as error:
        assert str(path) in str(error)
    # random bytes may land in pixel data only: then reading succeeds, which is fine


@pytest.mark.parametrize("keep", [0.1, 0.5, 0.9])
def test_truncated_db3(db3, tmp_path, keep):
    data = db3.read_bytes()
    path = tmp_path / "cut.db3"
    path.write_bytes(data[: int(len(data) * keep)])
    assert_clear_error(path, "db3|SQLite|database|recording|messages")


def test_db3_with_corrupt_frame(db3, tmp_path):
    path = tmp_path / "bad.db3"
    path.write_bytes(db3.read_bytes())
    with sqlite3.connect(path) as con:
        (topic_id,) = con.execute("SELECT id FROM topics WHERE name LIKE '%Color_0/image/data%'").fetchone()
        con.execute("UPDATE messages SET data = ? WHERE topic_id = ?", (b"\x00\x01\x00\x00garbage", topic_id))
    assert_clear_error(path, "corrupt|cannot decode")


def test_db3_without_messages(db3, tmp_path):
    path = tmp_path / "none.db3"
    path.write_bytes(db3.read_bytes())
    with sqlite3.connect(path) as con:
        con.execute("DELETE FROM messages")
    assert_clear_error(path, "no messages")


def test_db3_zstd_is_refused(db3, tmp_path):
    path = tmp_path / "zstd.db3"
    path.write_bytes(db3.read_bytes())
    with sqlite3.connect(path) as con:
        con.execute("UPDATE messages SET data = ? || data", (b"\x28\xb5\x2f\xfd",))
    assert_clear_error(path, "zstd")


def test_ros1_bag_that_is_not_realsense(tmp_path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    path = tmp_path / "other.bag"
    with Writer(path) as writer:
        conn = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        writer.write(
            conn, 1, ts.serialize_ros1(ts.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String")
        )
    assert_clear_error(path, "no /file_version")


def test_align_to_color(recording):
    path, expected, _options = recording
    pipe, _profile = play(path)
    fs = rs.align(rs.stream.color).process(pipe.wait_for_frames(1000))
    pipe.stop()
    depth, color = fs.get_depth_frame(), fs.get_color_frame()
    raw = np.asanyarray(depth.get_data())
    k = depth.profile.as_video_stream_profile().intrinsics
    kc = color.profile.as_video_stream_profile().intrinsics
    assert (k.fx, k.fy, k.ppx, k.ppy) == (kc.fx, kc.fy, kc.ppx, kc.ppy)
    assert raw.shape == np.asanyarray(color.get_data()).shape[:2]
    assert depth.get_units() == pytest.approx(float(expected["depth_units"]), rel=1e-6)
    # a plane of constant depth maps to the same depth
    assert set(np.unique(raw[raw > 0])) <= set(np.unique(expected["depth"][0]))
    with pytest.raises(RuntimeError, match="colour only"):
        rs.align(rs.stream.depth)


@pytest.mark.parametrize(("version", "suffix", "tol_units"), [("2.57", ".bag", 0), ("2.59", ".db3", 6)])
def test_align_matches_librealsense(tmp_path, version, suffix, tol_units):
    """rsbag.align against pyrealsense2's rs.align on the same recording, with real extrinsics.

    2.57's x86 wheel aligns with its SSE path, which rsbag follows: identical pixels.
    2.59 takes its scalar path, which rounds footprints differently: pixels land at most
    one colour pixel apart (the fixture's depth ramp: 2-3 units per pixel).
    """
    path = tmp_path / f"ext{suffix}"
    make_recording(version, path, "--frames", "3", "--baseline-m", "0.015")
    theirs = play_with_pyrealsense2(path, version, "--align")
    pipe, _ = play(path)
    align = rs.align(rs.stream.color)
    ours = {}
    for fs in drain(pipe):
        depth = align.process(fs).get_depth_frame()
        ours[depth.get_frame_number()] = np.asanyarray(depth.get_data()).astype(int)
    pipe.stop()
    for j, (number, _) in enumerate(theirs["frame_number"]):
        a, b = ours[int(number)], theirs["depth"][j].astype(int)
        assert a.shape == b.shape
        assert np.mean((a > 0) == (b > 0)) >= (1.0 if tol_units == 0 else 0.97)
        both = (a > 0) & (b > 0)
        assert np.mean(np.abs(a[both] - b[both]) <= tol_units) >= (1.0 if tol_units == 0 else 0.97)


@pytest.mark.parametrize("codec", [".png", ".jpg"])
def test_compressed_colour_decodes_in_the_files_channel_order(codec):
    """PNG (imagecodecs) and other codecs (OpenCV) give RGB as the file holds it; damage gives None."""
    import cv2

    from drivers.camera._rosbag2 import decode_image

    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[..., 0], rgb[:, :16, 1], rgb[12:, :, 2] = 200, 120, 60  # flat areas: JPEG keeps them close
    ok, encoded = cv2.imencode(codec, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))  # OpenCV encodes from BGR
    assert ok
    decoded = decode_image(encoded)
    assert decoded is not None and decoded.shape == rgb.shape
    if codec == ".png":
        np.testing.assert_array_equal(decoded, rgb)
    else:
        assert np.abs(decoded.astype(int) - rgb).mean() < 3  # lossy, but no channel swapped
    if codec == ".png":
        assert decode_image(encoded[: len(encoded) // 2]) is None  # cut short
    assert decode_image(np.zeros(0, np.uint8)) is None


def _png(pixels, colour, depth, filters):
    """A PNG file of ``pixels`` with the given row filter types (0 None, 1 Sub, 2 Up), written by hand."""
    import struct
    import zlib

    h, w = pixels.shape[:2]
    data = pixels.astype(">u2" if depth == 16 else np.uint8).reshape(h, -1).view(np.uint8)
    bpp = data.shape[1] // w
    rows = []
    for y, kind in enumerate(filters):
        line = data[y].astype(np.int64)
        if kind == 1:
            line = line - np.concatenate([np.zeros(bpp, np.int64), line[:-bpp]])
        elif kind == 2:
            line = line - (data[y - 1].astype(np.int64) if y else 0)
        rows.append(bytes([kind]) + (line % 256).astype(np.uint8).tobytes())

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    header = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)
    body = chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"".join(rows), 1)) + chunk(b"IEND", b"")
    return np.frombuffer(b"\x89PNG\r\n\x1a\n" + body, np.uint8)


@pytest.mark.parametrize(("colour", "channels"), [(0, 1), (2, 3), (4, 2), (6, 4)])
@pytest.mark.parametrize("depth", [8, 16])
@pytest.mark.parametrize("filters", ["none", "sub", "mixed"])
def test_simple_png_decodes_as_libpng(colour, channels, depth, filters):
    """rsbag's own PNG path (filter None or Sub on every row) gives libpng's pixels; others go to libpng."""
    import imagecodecs

    from drivers.camera._rosbag2 import decode_image, simple_png

    rng = np.random.default_rng(colour * 100 + depth)
    shape = (9, 13) if channels == 1 else (9, 13, channels)
    pixels = rng.integers(0, 2**depth, shape, dtype=np.uint16 if depth == 16 else np.uint8)
    kinds = {"none": [0] * 9, "sub": [1] * 9, "mixed": [1, 2] * 4 + [0]}[filters]
    png = _png(pixels, colour, depth, kinds)
    want = imagecodecs.png_decode(png)
    np.testing.assert_array_equal(want, pixels)  # the hand-written file is a valid PNG
    ours = simple_png(png)
    if filters == "mixed":
        assert ours is None
    else:
        assert ours is not None and ours.dtype == want.dtype
        np.testing.assert_array_equal(ours, want)
    np.testing.assert_array_equal(decode_image(png), want)
