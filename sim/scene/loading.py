"""Scene files (``sim/scenes/<name>.toml``): loading and validation, errors naming the file and dotted key."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sim.scene.spec import (
    CameraTruthSpec,
    GripperSpec,
    MarkerSpec,
    ObjectSpec,
    ObstacleSpec,
    PlaceSpec,
    RobotSpec,
    SceneSpec,
    TableSpec,
)
from sim.scene.ur3 import _JOINT_LIMITS_RAD, GRIPPER_MAX_OPENING_M
from vscbf_service.errors import ConfigError

# --------------------------------------------------------------------------- loading


def scenes_dir() -> Path:
    """Return the directory of the bundled scene files."""
    return Path(__file__).resolve().parents[1] / "scenes"  # sim/scene/loading.py


def load_scene(name_or_path: str | Path = "paper") -> SceneSpec:
    """Load and validate a scene: a bundled name (``"paper"``) or a path to a TOML file."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = scenes_dir() / f"{name_or_path}.toml"
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError as error:
        known = ", ".join(sorted(p.stem for p in scenes_dir().glob("*.toml")))
        raise ConfigError(f"no such scene file (bundled scenes: {known})", file=path) from error
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"not valid TOML: {error}", file=path) from error
    return scene_from_mapping(data, file=path)


class _Reader:
    """Typed access to parsed TOML with errors that name the file and dotted key."""

    def __init__(self, file: str | Path | None):
        self.file = file

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(message, file=self.file, key=key)

    def table(
        self, data: Any, key: str, known: Sequence[str], required: Sequence[str] = ()
    ) -> Mapping[str, Any]:
        if not isinstance(data, Mapping):
            raise self.error(key, f"must be a table, got {type(data).__name__}")
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise self.error(
                f"{key}.{unknown[0]}" if key else unknown[0],
                f"unknown key (known keys here: {', '.join(sorted(known))})",
            )
        for name in required:
            if name not in data:
                raise self.error(f"{key}.{name}" if key else name, "missing required key")
        return data

    def number(
        self,
        data: Mapping[str, Any],
        key: str,
        name: str,
        default: float | None = None,
        *,
        positive: bool = False,
    ) -> float:
        full = f"{key}.{name}"
        value = data.get(name, default)
        if value is None:
            raise self.error(full, "missing required key")
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise self.error(full, f"must be a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.error(full, f"must be > 0, got {value}")
        return float(value)

    def integer(
        self,
        data: Mapping[str, Any],
        key: str,
        name: str,
        default: int | None = None,
        *,
        lo: int = 0,
    ) -> int:
        full = f"{key}.{name}"
        value = data.get(name, default)
        if value is None:
            raise self.error(full, "missing required key")
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(full, f"must be an integer, got {value!r}")
        if value < lo:
            raise self.error(full, f"must be >= {lo}, got {value}")
        return value

    def vector(
        self,
        data: Mapping[str, Any],
        key: str,
        name: str,
        n: int,
        default: Sequence[float] | None = None,
        *,
        positive: bool = False,
    ) -> tuple[float, ...]:
        full = f"{key}.{name}"
        value = data.get(name, default)
        if value is None:
            raise self.error(full, "missing required key")
        if not isinstance(value, list | tuple) or len(value) != n:
            raise self.error(full, f"must be a list of {n} numbers, got {value!r}")
        out = []
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise self.error(f"{full}[{i}]", f"must be a finite number, got {v!r}")
            if positive and v <= 0:
                raise self.error(f"{full}[{i}]", f"must be > 0, got {v}")
            out.append(float(v))
        return tuple(out)

    def marker(self, data: Mapping[str, Any], key: str) -> MarkerSpec:
        marker_id = self.integer(data, key, "marker_id")
        if marker_id >= 587:
            raise self.error(f"{key}.marker_id", f"AprilTag 36h11 has ids 0..586, got {marker_id}")
        return MarkerSpec(marker_id, self.number(data, key, "marker_size_m", positive=True))


def scene_from_mapping(data: Mapping[str, Any], *, file: str | Path | None = None) -> SceneSpec:
    """Build a validated :class:`SceneSpec` from parsed TOML."""
    r = _Reader(file)
    top = r.table(
        data,
        "",
        ("scene", "table", "camera", "robot", "gripper", "object", "place", "obstacles"),
        ("scene", "object", "place", "obstacles"),
    )
    scene = r.table(top["scene"], "scene", ("name", "description"), ("name",))
    if not isinstance(scene["name"], str) or not scene["name"]:
        raise r.error("scene.name", f"must be a non-empty string, got {scene['name']!r}")
    description = scene.get("description", "")
    if not isinstance(description, str):
        raise r.error("scene.description", "must be a string")

    t = r.table(top.get("table", {}), "table", ("size_m", "centre_xy_m", "top_z_m", "height_m"))
    d = TableSpec()
    table = TableSpec(
        size_m=r.vector(t, "table", "size_m", 3, d.size_m, positive=True),  # type: ignore[arg-type]
        centre_xy_m=r.vector(t, "table", "centre_xy_m", 2, d.centre_xy_m),  # type: ignore[arg-type]
        top_z_m=r.number(t, "table", "top_z_m", d.top_z_m),
        height_m=r.number(t, "table", "height_m", d.height_m, positive=True),
    )

    c = r.table(
        top.get("camera", {}),
        "camera",
        ("width_px", "height_px", "fy_px", "mount_xyz_m", "mount_rpy_rad", "depth_range_m"),
    )
    dc = CameraTruthSpec()
    depth_range = r.vector(c, "camera", "depth_range_m", 2, dc.depth_range_m, positive=True)
    if depth_range[0] >= depth_range[1]:
        raise r.error("camera.depth_range_m", f"needs near < far, got {list(depth_range)}")
    camera = CameraTruthSpec(
        width_px=r.integer(c, "camera", "width_px", dc.width_px, lo=16),
        height_px=r.integer(c, "camera", "height_px", dc.height_px, lo=16),
        fy_px=r.number(c, "camera", "fy_px", dc.fy_px, positive=True),
        mount_xyz_m=r.vector(c, "camera", "mount_xyz_m", 3, dc.mount_xyz_m),  # type: ignore[arg-type]
        mount_rpy_rad=r.vector(c, "camera", "mount_rpy_rad", 3, dc.mount_rpy_rad),  # type: ignore[arg-type]
        depth_range_m=depth_range,  # type: ignore[arg-type]
    )

    rb = r.table(top.get("robot", {}), "robot", ("start_q_rad", "acceleration_rad_s2", "gripper_opening_m"))
    dr = RobotSpec()
    robot = RobotSpec(
        start_q_rad=r.vector(rb, "robot", "start_q_rad", 6, dr.start_q_rad),
        acceleration_rad_s2=r.number(
            rb, "robot", "acceleration_rad_s2", dr.acceleration_rad_s2, positive=True
        ),
        gripper_opening_m=r.number(rb, "robot", "gripper_opening_m", dr.gripper_opening_m),
    )
    if not 0.0 <= robot.gripper_opening_m <= GRIPPER_MAX_OPENING_M:
        raise r.error(
            "robot.gripper_opening_m",
            f"must be in [0, {GRIPPER_MAX_OPENING_M}], got {robot.gripper_opening_m}",
        )
    limits = _JOINT_LIMITS_RAD
    for i, (q, (lo, hi)) in enumerate(zip(robot.start_q_rad, limits, strict=True)):
        if not lo <= q <= hi:
            raise r.error(f"robot.start_q_rad[{i}]", f"{q} is outside the joint range [{lo:.4f}, {hi:.4f}]")

    o = r.table(
        top["object"],
        "object",
        ("marker_id", "marker_size_m", "xy_m", "size_m", "yaw_rad", "mass_kg"),
        ("marker_id", "marker_size_m", "xy_m"),
    )
    obj = ObjectSpec(
        marker=r.marker(o, "object"),
        xy_m=r.vector(o, "object", "xy_m", 2),  # type: ignore[arg-type]
        size_m=r.vector(o, "object", "size_m", 3, ObjectSpec.size_m, positive=True),  # type: ignore[arg-type]
        yaw_rad=r.number(o, "object", "yaw_rad", 0.0),
        mass_kg=r.number(o, "object", "mass_kg", ObjectSpec.mass_kg, positive=True),
    )
    if obj.marker.plate_m > min(obj.size_m[:2]) + 1e-9:
        raise r.error(
            "object.marker_size_m",
            f"plate {obj.marker.plate_m:.4f} m is larger than the object's top",
        )

    p = r.table(
        top["place"],
        "place",
        ("marker_id", "marker_size_m", "xy_m", "yaw_rad"),
        ("marker_id", "marker_size_m", "xy_m"),
    )
    place = PlaceSpec(
        r.marker(p, "place"),
        r.vector(p, "place", "xy_m", 2),  # type: ignore[arg-type]
        r.number(p, "place", "yaw_rad", 0.0),
    )

    raw_obstacles = top["obstacles"]
    if not isinstance(raw_obstacles, list) or not 1 <= len(raw_obstacles) <= 8:
        raise r.error("obstacles", "must be an array of 1 to 8 tables ([[obstacles]])")
    obstacles = []
    for i, raw in enumerate(raw_obstacles):
        key = f"obstacles[{i}]"
        ob = r.table(
            raw,
            key,
            ("name", "shape", "marker_id", "marker_size_m", "xy_m", "size_m", "yaw_rad"),
            ("shape", "marker_id", "marker_size_m", "xy_m", "size_m"),
        )
        shape = ob["shape"]
        if shape not in ("box", "cylinder"):
            raise r.error(f"{key}.shape", f"must be 'box' or 'cylinder', got {shape!r}")
        size = r.vector(ob, key, "size_m", 3 if shape == "box" else 2, positive=True)
        marker = r.marker(ob, key)
        top_side = min(size[:2]) if shape == "box" else size[0] * math.sqrt(2)
        if marker.plate_m > top_side + 1e-9:
            raise r.error(
                f"{key}.marker_size_m", f"plate {marker.plate_m:.4f} m does not fit on the top face"
            )
        name = ob.get("name", f"obstacle_{i}")
        if not isinstance(name, str) or not name.isidentifier():
            raise r.error(f"{key}.name", f"must be an identifier, got {name!r}")
        obstacles.append(
            ObstacleSpec(
                name,
                shape,
                marker,
                r.vector(ob, key, "xy_m", 2),  # type: ignore[arg-type]
                size,
                r.number(ob, key, "yaw_rad", 0.0),
            )
        )
    g = r.table(top.get("gripper", {}), "gripper", ("fiducial_marker_id", "fiducial_size_m"))
    default_fiducial = GripperSpec().fiducial
    assert default_fiducial is not None
    if g.get("fiducial_marker_id", default_fiducial.marker_id) == -1:
        gripper = GripperSpec(None)
    else:
        gripper = GripperSpec(MarkerSpec(
            r.integer(g, "gripper", "fiducial_marker_id", default_fiducial.marker_id),
            r.number(g, "gripper", "fiducial_size_m", default_fiducial.size_m, positive=True),
        ))
    ids = [obj.marker.marker_id, place.marker.marker_id, *(x.marker.marker_id for x in obstacles)]
    if gripper.fiducial is not None and gripper.fiducial.marker_id in ids:
        raise r.error("gripper.fiducial_marker_id", f"marker id {gripper.fiducial.marker_id} is used twice")
    for i, marker_id in enumerate(ids):
        if marker_id in ids[:i]:
            where = "object" if i == 0 else "place" if i == 1 else f"obstacles[{i - 2}]"
            raise r.error(f"{where}.marker_id", f"marker id {marker_id} is used twice")
    names = [x.name for x in obstacles]
    if len(set(names)) != len(names):
        raise r.error("obstacles", f"obstacle names must be unique, got {names}")
    return SceneSpec(
        scene["name"],
        table,
        camera,
        robot,
        obj,
        place,
        tuple(obstacles),
        description,
        str(file) if file is not None else None,
        gripper,
    )
