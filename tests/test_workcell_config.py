"""[[workcell.obstacles]]: the schema, its errors, and the configurations that declare a cell."""

from __future__ import annotations

import tomllib

import mujoco
import numpy as np
import pytest

from sim.scene import build_model, load_scene
from vscbf_service.config import config_dir, config_from_mapping, load_config
from vscbf_service.control.core import ControlCore
from vscbf_service.control.distances import Obstacle
from vscbf_service.errors import ConfigError


def _cell(*obstacles):
    return config_from_mapping({"workcell": {"obstacles": list(obstacles)}})


def test_every_shape_loads_and_becomes_a_coal_obstacle():
    cfg = _cell(
        {"name": "top", "shape": "plane"},
        {"name": "bin", "shape": "box", "size_m": [0.3, 0.2, 0.1], "xyz_m": [0.2, -0.3, 0.05]},
        {
            "name": "post",
            "shape": "cylinder",
            "size_m": [0.02, 0.8],
            "xyz_m": [-0.3, -0.3, 0.4],
            "rpy_rad": [0.0, 0.1, 0.0],
        },
        {"name": "lamp", "shape": "sphere", "size_m": [0.05], "xyz_m": [0.0, -0.4, 0.5]},
    )
    obstacles = [Obstacle.from_config(o) for o in cfg.workcell.obstacles]
    assert [o.kind for o in obstacles] == ["plane", "box", "cylinder", "sphere"]
    assert obstacles[1].size == (0.15, 0.1, 0.05)  # full sides in the file, half extents for coal
    assert obstacles[2].size == (0.02, 0.4)
    assert obstacles[2].rpy == (0.0, 0.1, 0.0)
    assert ControlCore(cfg).workcell == tuple(obstacles)


BAD = [
    ({"name": "b", "shape": "box", "size_m": [0.1, 0.1]}, "workcell.obstacles[0].size_m", "needs 3 sizes"),
    ({"name": "p", "shape": "plane", "size_m": [1.0]}, "workcell.obstacles[0].size_m", "needs 0 sizes"),
    ({"name": "s", "shape": "sphere", "size_m": [-0.1]}, "workcell.obstacles[0].size_m[0]", "> 0"),
    ({"shape": "sphere", "size_m": [0.1]}, "workcell.obstacles[0].name", "needs a name"),
    ({"name": "c", "shape": "cone", "size_m": [0.1]}, "workcell.obstacles[0].shape", "must be one of"),
    (
        {"name": "c", "shape": "sphere", "size_m": [0.1], "colour": "red"},
        "workcell.obstacles[0].colour",
        "unknown key",
    ),
    (
        {"name": "c", "shape": "sphere", "size_m": [0.1], "xyz_m": [0, 0]},
        "workcell.obstacles[0].xyz_m",
        "3 numbers",
    ),
]


@pytest.mark.parametrize(("entry", "key", "message"), BAD, ids=[b[1] + ":" + b[2] for b in BAD])
def test_bad_entries_are_refused_naming_the_key(entry, key, message):
    with pytest.raises(ConfigError, match=message) as info:
        _cell(entry)
    assert info.value.key == key


def test_duplicate_names_and_a_table_instead_of_an_array_are_refused():
    with pytest.raises(ConfigError, match="declared twice") as info:
        _cell({"name": "a", "shape": "plane"}, {"name": "a", "shape": "plane"})
    assert info.value.key == "workcell.obstacles[1].name"
    with pytest.raises(ConfigError, match=r"array of tables") as info:
        config_from_mapping({"workcell": {"obstacles": {"name": "a", "shape": "plane"}}})
    assert info.value.key == "workcell.obstacles"


def test_sim_toml_declares_the_scenes_table():
    cfg = load_config(config_dir() / "sim.toml")
    (table,) = [o for o in cfg.workcell.obstacles if o.name == "table"]
    scene = load_scene(cfg.service.scene)
    model = build_model(scene)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")
    assert model.geom_type[gid] == mujoco.mjtGeom.mjGEOM_BOX
    obstacle = Obstacle.from_config(table)
    np.testing.assert_allclose(obstacle.size, model.geom_size[gid], atol=1e-12)
    np.testing.assert_allclose(obstacle.xyz, data.geom_xpos[gid], atol=1e-12)
    np.testing.assert_allclose(data.geom_xmat[gid].reshape(3, 3), np.eye(3), atol=1e-12)
    assert obstacle.rpy == (0.0, 0.0, 0.0)


def test_the_real_cells_commented_example_is_a_valid_workcell():
    text = (config_dir() / "ur3-d435i.toml").read_text()
    assert load_config(config_dir() / "ur3-d435i.toml").workcell.obstacles == ()  # commented out
    example = text.split("An example cell:", 1)[1]
    lines = [
        ln[2:] if ln.startswith("# ") else ln.lstrip("#") for ln in example.splitlines() if ln.startswith("#")
    ]
    data = tomllib.loads("\n".join(lines))
    cfg = config_from_mapping(data)
    names = [o.name for o in cfg.workcell.obstacles]
    assert names == ["table", "back_wall", "bin", "lamp_post"]
    wall = Obstacle.from_config(cfg.workcell.obstacles[1])
    from vscbf_service.control.camera_model import rpy_matrix

    np.testing.assert_allclose(rpy_matrix(np.array(wall.rpy))[:, 2], [0.0, -1.0, 0.0], atol=1e-6)


def test_the_scene_draws_the_workcell_and_mujoco_measures_the_controllers_distances():
    from vscbf_service.control.robot_geometry import robot_shapes

    cell = _cell(
        {"name": "table", "shape": "box", "size_m": [1.2, 0.9, 0.04], "xyz_m": [0.0, -0.2, -0.02]},
        {"name": "wall", "shape": "plane", "xyz_m": [0.0, -0.6, 0.0], "rpy_rad": [-1.5707963, 0.0, 0.0]},
        {
            "name": "bin",
            "shape": "box",
            "size_m": [0.2, 0.15, 0.1],
            "xyz_m": [0.1, -0.35, 0.05],
            "rpy_rad": [0.0, 0.0, 0.4],
        },
        {"name": "post", "shape": "cylinder", "size_m": [0.03, 0.6], "xyz_m": [-0.2, -0.3, 0.3]},
        {"name": "lamp", "shape": "sphere", "size_m": [0.05], "xyz_m": [0.0, -0.3, 0.45]},
    )
    workcell = [Obstacle.from_config(o) for o in cell.workcell.obstacles]
    scene = load_scene("paper")
    model = build_model(scene, workcell)
    data = mujoco.MjData(model)
    names = {model.geom(i).name for i in range(model.ngeom)}
    assert {"workcell_wall", "workcell_bin", "workcell_post", "workcell_lamp"} <= names
    assert "workcell_table" not in names  # the scene's own table
    q = np.array([0.3, -1.4, 1.6, -1.8, -1.57, 0.2])
    arm = [
        model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)]
        for j in (
            "shoulder_pan_joint",
            "shoulder_lift_joint",
            "elbow_joint",
            "wrist_1_joint",
            "wrist_2_joint",
            "wrist_3_joint",
        )
    ]
    data.qpos[arm] = q
    mujoco.mj_forward(model, data)
    from vscbf_service.control.distances import RobotDistances

    shapes = [
        s
        for s in robot_shapes(scene.camera.mount_xyz_m, scene.camera.mount_rpy_rad, finger_closure_m=0.0)
        if s.name in ("palm", "flange", "camera_housing")
    ]
    ours = {p.name: p.distance_m for p in RobotDistances(shapes).distances(q, workcell[1:])}
    fromto = np.zeros(6)
    for shape in shapes:
        for o in workcell[1:]:
            g1 = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, shape.name)
            g2 = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"workcell_{o.name}")
            d = mujoco.mj_geomDistance(model, data, g1, g2, 10.0, fromto)
            assert d == pytest.approx(ours[f"{shape.name}/{o.name}"], abs=1e-4), (shape.name, o.name)
