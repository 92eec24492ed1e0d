"""The MJCF model of a scene, assembled with ElementTree: arm, gripper, camera, table, objects, actuators."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

from sim.scene.markers import marker_texture
from sim.scene.spec import CameraTruthSpec, MarkerSpec, ObstacleSpec, SceneSpec
from sim.scene.ur3 import (
    _ARMATURE,
    _FINGER_LENGTH_M,
    _FINGER_THICKNESS_M,
    _JOINT_LIMITS_RAD,
    _LINKS,
    _PALM_LENGTH_M,
    _SERVO_KP,
    _SERVO_KV,
    ARM_JOINTS,
    CAMERA_NAME,
    GRIPPER_MAX_OPENING_M,
    TCP_IN_FLANGE_M,
    _fmt,
    _mesh_dir,
    _quat,
    _rpy_quat,
    _yaw_quat,
)
from vscbf_service.control.camera_model import rpy_matrix
from vscbf_service.errors import ConfigError

# --------------------------------------------------------------------------- MJCF


def build_mjcf(scene: SceneSpec, *, texture_dir: Path | None = None) -> str:
    """Build the scene's MJCF as text (meshes and textures referenced by absolute path)."""
    root = ET.Element("mujoco", model=f"vscbf_{scene.name}")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true", meshdir=str(_mesh_dir()))
    ET.SubElement(root, "option", timestep="0.002", integrator="implicitfast", cone="elliptic", impratio="10")
    visual = ET.SubElement(root, "visual")
    ET.SubElement(
        visual,
        "global",
        offwidth=str(max(scene.camera.width_px, 640)),
        offheight=str(max(scene.camera.height_px, 480)),
    )
    ET.SubElement(visual, "quality", shadowsize="0", offsamples="0")
    # clip planes are relative to the extent (2 m): near 0.01 m, far 10 m
    ET.SubElement(visual, "map", znear="0.005", zfar="5")
    ET.SubElement(visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.45 0.45 0.45")
    ET.SubElement(root, "statistic", extent="2", center="0 -0.2 0.2")

    asset = ET.SubElement(root, "asset")
    for link in ("base", *(x[9] for x in _LINKS)):
        ET.SubElement(asset, "mesh", name=link, file=f"{link}.stl")
    ET.SubElement(asset, "material", name="ur_grey", rgba="0.72 0.74 0.78 1")
    ET.SubElement(asset, "material", name="ur_blue", rgba="0.35 0.55 0.75 1")
    ET.SubElement(asset, "material", name="dark", rgba="0.15 0.15 0.17 1")
    ET.SubElement(asset, "material", name="table", rgba="0.62 0.5 0.38 1")
    ET.SubElement(asset, "material", name="floor", rgba="0.3 0.3 0.32 1")
    markers = [scene.object.marker, scene.place.marker, *(o.marker for o in scene.obstacles)]
    if scene.gripper.fiducial is not None:
        markers.append(scene.gripper.fiducial)
    for m in markers:
        ET.SubElement(
            asset,
            "texture",
            name=f"tag{m.marker_id}",
            type="2d",
            file=str(marker_texture(m.marker_id, texture_dir)),
        )
        ET.SubElement(
            asset,
            "material",
            name=f"tag{m.marker_id}",
            texture=f"tag{m.marker_id}",
            texrepeat="1 1",
            specular="0",
            shininess="0",
            rgba="1 1 1 1",
        )

    default = ET.SubElement(root, "default")
    vis = ET.SubElement(default, "default", {"class": "visual"})
    ET.SubElement(vis, "geom", contype="0", conaffinity="0", group="2", density="0")
    col = ET.SubElement(default, "default", {"class": "collision"})
    ET.SubElement(
        col,
        "geom",
        contype="1",
        conaffinity="1",
        group="3",
        friction="1.2 0.02 0.001",
        condim="4",
        solref="0.004 1",
    )

    world = ET.SubElement(root, "worldbody")
    ET.SubElement(
        world,
        "light",
        name="sun",
        directional="true",
        pos="0 -0.2 2",
        dir="0 0 -1",
        diffuse="0.5 0.5 0.5",
        castshadow="false",
    )
    tb = scene.table
    floor_z = tb.top_z_m - tb.height_m
    ET.SubElement(
        world,
        "geom",
        name="floor",
        type="plane",
        size="3 3 0.1",
        pos=f"0 0 {floor_z}",
        material="floor",
        contype="1",
        conaffinity="1",
    )
    ET.SubElement(
        world,
        "geom",
        {
            "name": "table",
            "type": "box",
            "class": "collision",
            "material": "table",
            "group": "1",
            "size": _fmt(np.array(tb.size_m) / 2),
            "pos": _fmt((*tb.centre_xy_m, tb.top_z_m - tb.size_m[2] / 2)),
        },
    )
    _add_arm(world, scene)
    _add_object(world, scene)
    _add_place(world, scene)
    for obstacle in scene.obstacles:
        _add_obstacle(world, obstacle, tb.top_z_m)
    _add_actuators(root)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")


def _geom(parent: ET.Element, cls: str, **attrs: str) -> ET.Element:
    return ET.SubElement(parent, "geom", {"class": cls, **attrs})


def _add_arm(world: ET.Element, scene: SceneSpec) -> None:
    # base_link = base · Rz(π) (the URDF's base_link-base_fixed_joint is Rz(−π))
    body = ET.SubElement(world, "body", name="base_link", quat="0 0 0 1")
    ET.SubElement(
        body,
        "inertial",
        pos="0 0 0",
        mass="2",
        diaginertia="0.0030531654454 0.0030531654454 0.005625",
    )
    _geom(body, "visual", type="mesh", mesh="base", material="ur_grey")
    for i, (name, joint, xyz, rpy, axis, (lo, hi), mass, com, inertia, mesh) in enumerate(_LINKS):
        body = ET.SubElement(body, "body", name=name, pos=_fmt(xyz), quat=_rpy_quat(rpy), gravcomp="1")
        ET.SubElement(body, "inertial", pos=_fmt(com), mass=str(mass), diaginertia=_fmt(inertia))
        ET.SubElement(
            body,
            "joint",
            name=joint,
            axis=_fmt(axis),
            range=f"{lo} {hi}",
            armature=str(_ARMATURE[i]),
            actuatorgravcomp="true",
        )
        _geom(body, "visual", type="mesh", mesh=mesh, material="ur_blue" if i % 2 else "ur_grey")
    # the flange: wrist_3's disc, axis along the link's y
    _geom(
        body,
        "collision",
        name="flange",
        type="cylinder",
        size="0.032 0.012",
        pos="0 0.068 0",
        quat=_rpy_quat((math.pi / 2, 0, 0)),
        material="dark",
        group="1",
    )
    tool0 = ET.SubElement(
        body,
        "body",
        name="tool0",
        pos="0 0.0819 0",
        quat=_rpy_quat((-math.pi / 2, 0, 0)),
        gravcomp="1",
    )
    _add_gripper(tool0, scene)
    _add_camera(tool0, scene.camera)


def _add_gripper(tool0: ET.Element, scene: SceneSpec) -> None:
    gripper = ET.SubElement(tool0, "body", name="gripper", gravcomp="1")
    fiducial = scene.gripper.fiducial
    if fiducial is not None:
        # the tag's centre at the tool centre point, its face (the plate's +z) towards the camera
        tcp = np.asarray(TCP_IN_FLANGE_M)
        n = np.asarray(scene.camera.mount_xyz_m) - tcp
        n /= np.linalg.norm(n)
        x = np.array([1.0, 0.0, 0.0]) - n[0] * n
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(n, x), n])
        half = fiducial.plate_m / 2
        _geom(
            gripper,
            "visual",
            name="fiducial_marker",
            type="box",
            size=f"{half} {half} 0.0005",
            pos=_fmt(tcp - 0.0005 * n),
            quat=_fmt(_quat(R)),
            material=f"tag{fiducial.marker_id}",
            group="1",
        )
    _geom(
        gripper,
        "collision",
        name="palm",
        type="box",
        size=f"0.055 0.016 {_PALM_LENGTH_M / 2}",
        pos=f"0 0 {_PALM_LENGTH_M / 2}",
        material="dark",
        group="1",
        mass="0.3",
    )
    half_open = GRIPPER_MAX_OPENING_M / 2
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = ET.SubElement(
            gripper,
            "body",
            name=f"finger_{side}",
            gravcomp="1",
            pos=f"{sign * (half_open + _FINGER_THICKNESS_M / 2)} 0 {_PALM_LENGTH_M}",
        )
        # joint value s = how far the finger has closed from fully open [m]
        ET.SubElement(
            finger,
            "joint",
            name=f"finger_{side}_joint",
            type="slide",
            axis=_fmt((-sign, 0, 0)),
            range=f"0 {half_open}",
            damping="5",
            armature="0.01",
        )
        _geom(
            finger,
            "collision",
            name=f"finger_{side}_pad",
            type="box",
            size=f"{_FINGER_THICKNESS_M / 2} 0.012 {_FINGER_LENGTH_M / 2}",
            pos=f"0 0 {_FINGER_LENGTH_M / 2}",
            material="ur_grey",
            group="1",
            mass="0.05",
            friction="2 0.05 0.002",
        )


def _add_camera(tool0: ET.Element, cam: CameraTruthSpec) -> None:
    R_optical = rpy_matrix(np.asarray(cam.mount_rpy_rad, dtype=float))
    body = ET.SubElement(
        tool0,
        "body",
        name="camera",
        pos=_fmt(cam.mount_xyz_m),
        quat=_fmt(_quat(R_optical)),
        gravcomp="1",
    )
    # D435i housing 90 x 25 x 25 mm, behind the lens (optical z < 0) so it never occludes the view
    _geom(
        body,
        "collision",
        name="camera_housing",
        type="box",
        size="0.045 0.0125 0.0125",
        pos="0.0 0 -0.0135",
        material="dark",
        group="1",
        mass="0.072",
    )
    ET.SubElement(body, "site", name="camera_optical", size="0.003", rgba="1 0 0 1", group="4")
    # MuJoCo cameras look along −z with +y up: R_mujoco = R_optical · Rx(π)
    ET.SubElement(body, "camera", name=CAMERA_NAME, quat="0 1 0 0", fovy=f"{cam.fovy_deg:.10g}")


def _add_marker_plate(body: ET.Element, marker: MarkerSpec, z: float, name: str) -> None:
    half = marker.plate_m / 2
    _geom(
        body,
        "visual",
        name=f"{name}_marker",
        type="box",
        size=f"{half} {half} 0.0005",
        pos=f"0 0 {z + 0.0005}",
        material=f"tag{marker.marker_id}",
        group="1",
    )


def _add_object(world: ET.Element, scene: SceneSpec) -> None:
    o = scene.object
    sx, sy, sz = o.size_m
    body = ET.SubElement(
        world,
        "body",
        name="object",
        pos=_fmt((*o.xy_m, scene.table.top_z_m + sz / 2)),
        quat=_yaw_quat(o.yaw_rad),
    )
    ET.SubElement(body, "freejoint", name="object_free")
    _geom(
        body,
        "collision",
        name="object_box",
        type="box",
        size=_fmt((sx / 2, sy / 2, sz / 2)),
        rgba="0.8 0.2 0.15 1",
        group="1",
        mass=str(o.mass_kg),
    )
    _add_marker_plate(body, o.marker, sz / 2, "object")


def _add_place(world: ET.Element, scene: SceneSpec) -> None:
    p = scene.place
    body = ET.SubElement(
        world,
        "body",
        name="place",
        pos=_fmt((*p.xy_m, scene.table.top_z_m)),
        quat=_yaw_quat(p.yaw_rad),
    )
    side = p.marker.plate_m * 1.6
    _geom(
        body,
        "collision",
        name="place_pad",
        type="box",
        size=f"{side / 2} {side / 2} 0.001",
        pos="0 0 0.001",
        rgba="0.2 0.6 0.25 1",
        group="1",
    )
    _add_marker_plate(body, p.marker, 0.002, "place")


def _add_obstacle(world: ET.Element, o: ObstacleSpec, table_z: float) -> None:
    h = o.height_m
    body = ET.SubElement(world, "body", name=o.name, pos=_fmt((*o.xy_m, table_z)), quat=_yaw_quat(o.yaw_rad))
    size = f"{o.size_m[0] / 2} {o.size_m[1] / 2} {h / 2}" if o.shape == "box" else f"{o.size_m[0]} {h / 2}"
    _geom(
        body,
        "collision",
        name=f"{o.name}_geom",
        type=o.shape,
        size=size,
        pos=f"0 0 {h / 2}",
        rgba="0.85 0.75 0.2 1",
        group="1",
    )
    _add_marker_plate(body, o.marker, h, o.name)


def _add_actuators(root: ET.Element) -> None:
    act = ET.SubElement(root, "actuator")
    for i, (joint, (lo, hi)) in enumerate(zip(ARM_JOINTS, _JOINT_LIMITS_RAD, strict=True)):
        ET.SubElement(
            act,
            "intvelocity",
            name=joint.removesuffix("_joint"),
            joint=joint,
            kp=str(_SERVO_KP[i]),
            kv=str(_SERVO_KV[i]),
            actrange=f"{lo} {hi}",
        )
    for side in ("left", "right"):
        ET.SubElement(
            act,
            "position",
            name=f"finger_{side}",
            joint=f"finger_{side}_joint",
            kp="400",
            kv="20",
            ctrlrange=f"0 {GRIPPER_MAX_OPENING_M / 2}",
            forcerange="-15 15",
        )


def build_model(scene: SceneSpec) -> mujoco.MjModel:
    """Compile the scene's MuJoCo model."""
    try:
        return mujoco.MjModel.from_xml_string(build_mjcf(scene))
    except ValueError as error:
        raise ConfigError(f"MuJoCo refused the scene's model: {error}", file=scene.file) from error
