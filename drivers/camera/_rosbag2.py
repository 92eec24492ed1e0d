"""Reader of RealSense rosbag2 .db3 recordings (librealsense 2.58 and newer).

librealsense writes the SQLite file alone, with only the ``topics`` and ``messages``
tables and no ``metadata.yaml``, so rosbags' rosbag2 Reader refuses it: the tables
are read here and the CDR payloads deserialized with rosbags' typestore.

Layout: ``/file_version`` (std_msgs/UInt32); per stream
``/device_0/sensor_<s>/<Kind>_<i>/info`` and ``.../camera_info`` as std_msgs/String
(``encoding=Z16;fps=30`` and ``width=..;height=..;fx=..;ppx=..;fy=..;ppy=..;model=..;
coeffs=a,b,c,d,e``); frames on ``.../image/data`` (sensor_msgs/Image) or
``.../image/data/compressed`` (sensor_msgs/CompressedImage, ``"rgb8; png compressed
bgr8"``) and ``.../image/data/compressedDepth`` (``"16UC1; compressedDepth png"``: a
12-byte header, then a 16-bit PNG); ``.../image/metadata`` as a String
(``Frame number=..;timestamp=..;...``) right after its frame; options as Strings on
``/device_0/sensor_<s>/option/<Name>/value`` (``Depth_Units`` [m]).
"""

from __future__ import annotations

import functools
import re
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import deflate
import imagecodecs
import numpy as np

from drivers.camera._recording import (
    INFO_TOPIC,
    OPTION_TOPIC,
    ROS_ENCODINGS,
    STREAM_TOPIC,
    Distortion,
    Extrinsics,
    RawFrame,
    Recording,
    StreamIntrinsics,
    StreamKind,
    StreamSpec,
    check_image,
    f32,
    parse_key_values,
    unpack_rows,
)

#: bytes of the compressedDepth header before the PNG (int32 format, 2 float32 quantisation params)
COMPRESSED_DEPTH_HEADER = 12
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
_FRAME_TOPICS = ("image/data", "image/data/compressed", "image/data/compressedDepth")


def _database_size(header: bytes) -> int | None:
    """Size [bytes] that a SQLite file's header promises (page size x page count), if it says."""
    if len(header) < 100:
        return None
    page_size = int.from_bytes(header[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    pages = int.from_bytes(header[28:32], "big")
    change, valid_for = header[24:28], header[92:96]
    return page_size * pages if pages and change == valid_for else None


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


#: PNG colour types this module decodes itself: channels per pixel (grey, RGB, grey+alpha, RGBA)
_PNG_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}


def simple_png(payload: np.ndarray) -> np.ndarray | None:
    """A PNG whose rows all have filter None, or all Sub, decoded; None for any other PNG.

    librealsense writes depth as 16-bit greyscale PNG without row filters and colour as
    8-bit RGB with the Sub filter on every row, at zlib's fastest level. Such a file is
    an inflate (libdeflate, to the known size), for Sub a running sum along each row
    (imagecodecs' delta decoder, byte by byte per channel, modulo 256, as PNG defines
    it) and for 16 bits a byte swap: about twice as fast as libpng for colour and six
    times for depth. Anything else (other filters, palettes, interlacing, bit depths
    under 8) returns None, for libpng. Pixels are (h, w) or (h, w, channels) in the
    file's channel order.
    """
    data = np.ascontiguousarray(payload, dtype=np.uint8).data.cast("B")  # a memoryview: no copy
    if data[:8] != _PNG_SIGNATURE:
        return None
    pos, header, idat = 8, None, []
    while pos + 8 <= len(data):
        length = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        if len(body) != length:
            return None
        if kind == b"IHDR":
            header = body
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + length
    if header is None or len(header) != 13 or not idat:
        return None
    width, height = int.from_bytes(header[0:4], "big"), int.from_bytes(header[4:8], "big")
    depth, colour, interlace = header[8], header[9], header[12]
    channels = _PNG_CHANNELS.get(colour)
    if channels is None or interlace != 0 or depth not in (8, 16) or not width or not height:
        return None
    item = depth // 8
    pixel_bytes = channels * item
    stride = 1 + width * pixel_bytes
    try:
        raw = deflate.zlib_decompress(idat[0] if len(idat) == 1 else b"".join(idat), stride * height)
    except deflate.DeflateError:
        return None  # let libpng say what is wrong
    if len(raw) != stride * height:
        return None
    rows = np.frombuffer(raw, np.uint8).reshape(height, stride)
    filters = rows[:, 0]
    if filters.any() and not (filters == 1).all():
        return None  # Up, Average, Paeth or a mix: libpng's
    lanes = rows[:, 1:].reshape(height, width, pixel_bytes)  # a view, each pixel's bytes
    if filters[0] == 1:  # Sub: each byte plus the same byte of the pixel on its left
        lanes = imagecodecs.delta_decode(lanes, axis=1)  # a new array
    shape = (height, width) if channels == 1 else (height, width, channels)
    if item == 1:
        return np.ascontiguousarray(lanes).reshape(shape)
    return lanes.view(">u2").astype(np.uint16).reshape(shape)


def decode_image(payload: np.ndarray) -> np.ndarray | None:
    """A compressed image's pixels, colour channels in the file's order (RGB, RGBA); None if corrupt.

    PNG (what librealsense writes) by :func:`simple_png` when its rows are as
    librealsense filters them, else by libpng through imagecodecs (which gives the
    file's channel order, and decodes colour frames about twice as fast as OpenCV);
    anything else (JPEG from other writers) by OpenCV, reordered from its BGR.
    """
    if not payload.size:
        return None
    if payload[:8].tobytes() == _PNG_SIGNATURE:
        simple = simple_png(payload)
        if simple is not None:
            return simple
        try:
            image: np.ndarray = imagecodecs.png_decode(payload)  # type: ignore[arg-type]  # any buffer
        except imagecodecs.PngError:
            return None
        return image
    import cv2

    decoded = cv2.imdecode(payload, cv2.IMREAD_UNCHANGED)
    if decoded is not None and decoded.ndim == 3 and decoded.shape[2] in (3, 4):
        decoded = decoded[..., [2, 1, 0, 3][: decoded.shape[2]]]
    return decoded


#: (stream format, channels decoded) -> the decoded channels (file order, RGB[A]) that make it
_CHANNELS_FROM_FILE: dict[tuple[str, int], list[int]] = {
    ("bgr8", 3): [2, 1, 0],
    ("rgb8", 4): [0, 1, 2],
    ("bgr8", 4): [2, 1, 0],
    ("bgra8", 4): [2, 1, 0, 3],
}


@functools.cache
def _typestore() -> Any:
    """Rosbags' ROS2 typestore, built once (building one takes about 0.1 s)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


class Rosbag2Recording(Recording):
    """An open rosbag2 .db3 recording."""

    def __init__(self, path: Path):
        self.path = path
        self._db: sqlite3.Connection | None = None
        self._ts = _typestore()
        size = path.stat().st_size
        if size == 0:
            raise self.error("the file is empty (no SQLite database)")
        with open(path, "rb") as fh:
            header = fh.read(100)
        expected = _database_size(header)
        if expected is not None and size < expected:
            raise self.error(f"truncated: {size} bytes, the SQLite header says {expected}")
        try:
            self._db = db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
            tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        except sqlite3.Error as error:
            raise self.error(f"not a readable SQLite rosbag2 file ({error})") from error
        try:
            if not {"topics", "messages"} <= tables:
                raise self.error(f"not a rosbag2 file: tables {sorted(tables)}, need topics and messages")
            self._read_static()
        except sqlite3.Error as error:
            self.close()
            raise self.error(f"corrupt SQLite database ({error})") from error
        except Exception:
            self.close()
            raise

    def _sql(self, query: str, params: tuple[Any, ...] | list[Any] = ()) -> sqlite3.Cursor:
        if self._db is None:
            raise self.error("the recording is closed")
        return self._db.execute(query, params)

    def _deserialize(self, data: bytes, msgtype: str, where: str) -> Any:
        if data[:4] == _ZSTD_MAGIC:
            raise self.error(f"{where}: zstd-compressed messages (only the RealSense SDK plays these)")
        try:
            return self._ts.deserialize_cdr(bytes(data), msgtype)
        except Exception as error:  # rosbags' SerdeError and decoding errors of a corrupt payload
            raise self.error(
                f"{where}: corrupt {msgtype} message ({type(error).__name__}: {error})"
            ) from error

    def _first(self, topic_id: int, msgtype: str, topic: str) -> Any:
        row = self._sql(
            "SELECT data FROM messages WHERE topic_id=? ORDER BY timestamp, id LIMIT 1", (topic_id,)
        ).fetchone()
        return None if row is None else self._deserialize(row[0], msgtype, topic)

    def _read_static(self) -> None:
        rows = self._sql("SELECT id, name, type, serialization_format FROM topics").fetchall()
        (count,) = self._sql("SELECT COUNT(*) FROM messages").fetchone()
        if not rows or count == 0:
            raise self.error("the database holds no messages (empty recording)")
        self._topics = {int(i): (str(name), str(typ)) for i, name, typ, _fmt in rows}
        by_name = {name: (i, typ) for i, (name, typ) in self._topics.items()}
        if "/file_version" not in by_name:
            raise self.error("not a RealSense recording: no /file_version topic")
        for _i, name, _typ, fmt in rows:
            if fmt != "cdr":
                raise self.error(f"{name}: serialization {fmt!r} is not supported (need cdr)")
        version_msg = self._first(*by_name["/file_version"], "/file_version")
        self.file_version = int(version_msg.data) if version_msg is not None else 0
        t0, t1 = self._sql("SELECT MIN(timestamp), MAX(timestamp) FROM messages").fetchone()
        self._start_ns = int(t0)
        self.duration_ns = int(t1) - int(t0)

        streams: dict[str, StreamSpec] = {}
        self._frame_topics: dict[int, StreamSpec] = {}
        self._metadata_topics: dict[int, StreamSpec] = {}
        for topic_id, (name, typ) in sorted(self._topics.items()):
            m = STREAM_TOPIC.match(name)
            if not m or m.group(5) not in _FRAME_TOPICS:
                continue
            prefix = name[: name.index("/image/")]
            if prefix not in streams:
                streams[prefix] = self._stream(
                    prefix, int(m.group(2)), StreamKind(m.group(3)), int(m.group(4))
                )
            if typ not in ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"):
                raise self.error(f"{name}: frames of type {typ} are not supported")
            self._frame_topics[topic_id] = streams[prefix]
        counts = dict(self._sql("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id").fetchall())
        frames_of: dict[str, int] = {}
        for topic_id, spec in self._frame_topics.items():
            frames_of[spec.name] = frames_of.get(spec.name, 0) + int(counts.get(topic_id, 0))
        for _topic_id, (name, _typ) in sorted(self._topics.items()):
            m = STREAM_TOPIC.match(name)
            if m and m.group(5) == "info" and frames_of.get(f"{m.group(3)}_{m.group(4)}", 0) == 0:
                raise self.error(
                    f"stream {m.group(3)}_{m.group(4)} is recorded ({name}) but has no frames "
                    "(the recording stopped before its first frame?)"
                )
        if not streams:
            raise self.error("no depth or colour frames in the recording")
        for topic_id, (name, _typ) in self._topics.items():
            for prefix, spec in streams.items():
                if name == prefix + "/image/metadata":
                    self._metadata_topics[topic_id] = spec
        self.streams = tuple(streams.values())

        self.device_info, self.sensor_info = {}, {}
        for topic_id, (name, typ) in sorted(self._topics.items()):
            m = INFO_TOPIC.match(name)
            if m is None or typ != "std_msgs/msg/String":
                continue
            query = "SELECT data FROM messages WHERE topic_id=? ORDER BY timestamp, id"
            found = self._sql(query, (topic_id,))
            sensor = m.group(2)
            target = self.device_info if sensor is None else self.sensor_info.setdefault(int(sensor), {})
            for (data,) in found.fetchall():
                target.update(parse_key_values(str(self._deserialize(data, typ, name).data)))
        self.depth_units_m = None
        depth_sensors = {s.sensor for s in self.streams if s.kind is StreamKind.DEPTH}
        for topic_id, (name, typ) in self._topics.items():
            m = OPTION_TOPIC.match(name)
            if m and m.group(3) == "Depth_Units" and int(m.group(2)) in depth_sensors:
                msg = self._first(topic_id, typ, name)
                if msg is not None:
                    try:
                        self.depth_units_m = f32(float(msg.data))
                    except (TypeError, ValueError) as error:
                        raise self.error(f"{name}: depth units {msg.data!r} are not a number") from error

    def _extrinsics(self, topic_id: int, name: str, typ: str) -> Extrinsics:
        """``rotation=9 numbers (column-major);translation=3 numbers`` on ``.../tf/ref_<n>``."""
        msg = self._first(topic_id, typ, name)
        kv = parse_key_values(str(getattr(msg, "data", "")))
        try:
            r = [float(x) for x in kv["rotation"].split(",")]
            t = [float(x) for x in kv["translation"].split(",")]
            group = int(re.sub(r"\D", "", name.rsplit("/", 1)[1]) or 0)
            if len(r) != 9 or len(t) != 3:
                raise ValueError("need 9 rotation and 3 translation numbers")
        except (KeyError, ValueError) as error:
            raise self.error(f"{name}: unreadable extrinsics {kv} ({error})") from error
        rotation = tuple(
            float(x) for x in np.array(r).reshape(3, 3).T.reshape(-1)
        )  # column-major in the file
        return Extrinsics(group, rotation, (t[0], t[1], t[2]))

    def _stream(self, prefix: str, sensor: int, kind: StreamKind, index: int) -> StreamSpec:
        by_name = {name: (i, typ) for i, (name, typ) in self._topics.items()}
        fields: dict[str, dict[str, str]] = {}
        for leaf in ("info", "camera_info"):
            topic = f"{prefix}/{leaf}"
            if topic not in by_name:
                raise self.error(f"{prefix}: stream has frames but no {leaf} topic (truncated?)")
            msg = self._first(*by_name[topic], topic)
            if msg is None or not isinstance(getattr(msg, "data", None), str):
                raise self.error(f"{topic}: missing or not a string message")
            fields[leaf] = parse_key_values(msg.data)
        info, cam = fields["info"], fields["camera_info"]
        fmt = info.get("encoding", "").lower()
        fmt = fmt if fmt in ("z16", "rgb8", "bgr8", "rgba8", "bgra8", "y8") else ROS_ENCODINGS.get(fmt, "")
        if not fmt:
            raise self.error(f"{prefix}/info: encoding {info.get('encoding')!r} is not supported")
        try:
            coeffs = tuple(f32(float(c)) for c in cam.get("coeffs", "0,0,0,0,0").split(",") if c.strip())
            intr = StreamIntrinsics(
                int(cam["width"]),
                int(cam["height"]),
                f32(float(cam["fx"])),
                f32(float(cam["fy"])),
                f32(float(cam["ppx"])),
                f32(float(cam["ppy"])),
                Distortion.from_file(cam.get("model", "None")),
                (coeffs + (0.0,) * 5)[:5],
            )
            fps = int(float(info.get("fps", "0")))
        except (KeyError, ValueError) as error:
            raise self.error(f"{prefix}/camera_info: unreadable intrinsics {cam} ({error})") from error
        extrinsics = None
        for topic_id, (name, typ) in self._topics.items():
            if name.startswith(prefix + "/tf/") and typ == "std_msgs/msg/String":
                extrinsics = self._extrinsics(topic_id, name, typ)
        return StreamSpec(kind, index, sensor, fps, fmt, intr, extrinsics)

    def _decode(self, spec: StreamSpec, msgtype: str, msg: Any, where: str) -> np.ndarray:
        if msgtype == "sensor_msgs/msg/Image":
            if (int(msg.width), int(msg.height)) != (spec.intrinsics.width, spec.intrinsics.height):
                raise self.error(f"{where}: image is {msg.width}x{msg.height}, the stream says otherwise")
            return unpack_rows(self.path, spec, msg.data, int(msg.step), bool(msg.is_bigendian), where)
        fmt = str(msg.format)
        payload = np.asarray(msg.data, dtype=np.uint8)
        if "compressedDepth" in fmt:
            if not fmt.lower().startswith(("16uc1", "mono16")):
                raise self.error(f"{where}: compressedDepth {fmt!r} is not supported (need 16UC1)")
            payload = payload[COMPRESSED_DEPTH_HEADER:]
        image = decode_image(payload)
        if image is None:
            raise self.error(f"{where}: cannot decode the {fmt!r} image (corrupt)")
        if image.ndim == 3:  # channels in the file's order (RGB, RGBA): the stream's order
            order = _CHANNELS_FROM_FILE.get((spec.format, image.shape[2]))
            if order is not None:
                image = image[..., order]
        return check_image(self.path, spec, np.ascontiguousarray(image), where)

    def frames(self, start_ns: int = 0) -> Iterator[RawFrame]:
        """Decoded frames in recording order, each with its metadata's number and timestamp.

        Decoded one by one in this thread: on the 2-core machine this was measured on,
        worker threads made replay slower (alternating plays of a 640x480 .db3 under
        load: 461 framesets/s in line, 292 with one decoding thread, 310 with two).
        """
        ids = sorted(set(self._frame_topics) | set(self._metadata_topics))
        marks = ",".join("?" * len(ids))
        pending: dict[str, tuple[np.ndarray, int]] = {}
        counters: dict[str, int] = {}

        def fallback(spec: StreamSpec) -> RawFrame:
            pixels, t = pending.pop(spec.name)
            counters[spec.name] = counters.get(spec.name, 0) + 1
            return RawFrame(spec, pixels, counters[spec.name], t * 1e-6, t, "Hardware Clock")

        try:
            cursor = self._sql(
                f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) "
                "AND timestamp >= ? ORDER BY timestamp, id",
                [*ids, self._start_ns + start_ns],
            )
            for topic_id, stamp, data in cursor:
                name, msgtype = self._topics[topic_id]
                t = int(stamp) - self._start_ns
                where = f"{name} at {t * 1e-9:.3f} s"
                if topic_id in self._frame_topics:
                    spec = self._frame_topics[topic_id]
                    if spec.name in pending:
                        yield fallback(spec)
                    msg = self._deserialize(data, msgtype, where)
                    pending[spec.name] = (self._decode(spec, msgtype, msg, where), t)
                    continue
                spec = self._metadata_topics[topic_id]
                if spec.name not in pending:
                    continue
                meta = parse_key_values(str(self._deserialize(data, msgtype, where).data))
                pixels, t_frame = pending.pop(spec.name)
                try:
                    number = int(meta["Frame number"])
                    timestamp_ms = float(meta["timestamp"])
                except (KeyError, ValueError) as error:
                    raise self.error(f"{where}: metadata without a frame number or timestamp") from error
                counters[spec.name] = number
                domain = meta.get("timestamp_domain", "Hardware Clock")
                yield RawFrame(spec, pixels, number, timestamp_ms, t_frame, domain)
        except sqlite3.Error as error:
            raise self.error(f"corrupt SQLite database while reading frames ({error})") from error
        for spec in self.streams:
            if spec.name in pending:
                yield fallback(spec)

    def close(self) -> None:
        """Close the database."""
        db = getattr(self, "_db", None)
        if db is not None:
            db.close()
            self._db = None
