"""vscbf_service.config: loading core.toml and refusing bad files with file + dotted key."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from vscbf_service.config import (
    VscbfConfig,
    config_dir,
    config_from_mapping,
    gain_matrix,
    load_config,
)
from vscbf_service.errors import ConfigError, VscbfError


def _write(tmp_path: Path, text: str, name: str = "bad_config.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _refusal(path: Path, key: str) -> ConfigError:
    """Load ``path``, expect a ConfigError naming the file and ``key``; return it."""
    with pytest.raises(ConfigError) as info:
        load_config(path)
    error = info.value
    assert isinstance(error, VscbfError)
    message = str(error)
    assert str(path) in message, message
    assert key in message, message
    assert error.key == key
    assert error.file == str(path)
    return error


# --------------------------------------------------------------------------- loading


def test_core_toml_loads():
    path = config_dir() / "core.toml"
    assert path.is_file()
    cfg = load_config()
    assert isinstance(cfg, VscbfConfig)
    assert load_config(path) == cfg
    # the loaded values are the file's (not silently the defaults)
    with open(path, "rb") as fh:
        raw = tomllib.load(fh)
    assert cfg.estimator.memory_size == raw["estimator"]["memory_size"]
    assert cfg.camera.width_px == raw["camera"]["width_px"]
    raw_b = np.array(raw["controller"]["B"], dtype=float)
    B = gain_matrix(cfg.controller.B)
    np.testing.assert_array_equal(B, np.diag(raw_b) if raw_b.ndim == 1 else raw_b)
    assert B.shape == (2, 2) and gain_matrix(cfg.estimator.K).shape == (3, 3)
    bounds = cfg.camera.bounds
    assert bounds.mount_xyz_m == tuple(tuple(iv) for iv in raw["camera"]["bounds"]["mount_xyz_m"])


def test_explicit_path_loads(tmp_path):
    path = _write(tmp_path, "[estimator]\nmemory_size = 30\n", "good.toml")
    cfg = load_config(path)
    assert cfg.estimator.memory_size == 30
    assert cfg.controller == VscbfConfig().controller


def test_full_gain_matrix_and_diagonal_are_equivalent():
    full = config_from_mapping({"controller": {"B": [[3.0, 1.0], [1.0, 2.0]]}})
    np.testing.assert_array_equal(gain_matrix(full.controller.B), [[3.0, 1.0], [1.0, 2.0]])
    diag = config_from_mapping({"controller": {"B": [3.0, 2.0]}})
    np.testing.assert_array_equal(gain_matrix(diag.controller.B), np.diag([3.0, 2.0]))


def test_integer_is_accepted_for_a_float():
    cfg = config_from_mapping({"estimator": {"gamma": 7}})
    assert cfg.estimator.gamma == 7.0
    assert isinstance(cfg.estimator.gamma, float)


# --------------------------------------------------------------------------- refusals


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[estimator]\nbogus = 1\n", "estimator.bogus"),
        ("bogus_section = 1\n", "bogus_section"),
        ("[camera.nominal]\nfocal = 600.0\n", "camera.nominal.focal"),
    ],
)
def test_unknown_key_is_refused(tmp_path, text, key):
    error = _refusal(_write(tmp_path, text), key)
    assert "unknown key" in str(error)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('[estimator]\ngamma = "20"\n', "estimator.gamma"),  # string for a float
        ("[estimator]\nmemory_size = 24.0\n", "estimator.memory_size"),  # float for an int
        ("[estimator]\ngamma = true\n", "estimator.gamma"),  # bool for a number
        ("[estimator]\nmemory_size = true\n", "estimator.memory_size"),  # bool for an int
        ("[filter]\nd_s_m = false\n", "filter.d_s_m"),
        ("[camera]\nend_effector_px = [320.0, true]\n", "camera.end_effector_px[1]"),
        ("[camera]\nend_effector_px = [320.0]\n", "camera.end_effector_px"),  # wrong length
        ('[estimator]\nscaling = "unit"\n', "estimator.scaling"),  # not a Literal choice
        ("[estimator]\nK = 1.0\n", "estimator.K"),  # scalar for a gain
        ("estimator = 3\n", "estimator"),  # value for a section
    ],
)
def test_wrong_type_is_refused(tmp_path, text, key):
    _refusal(_write(tmp_path, text), key)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[controller]\nB = [[1.0, 2.0], [2.0, 1.0]]\n", "controller.B"),  # eigenvalues 3, -1
        ("[controller]\nB = [1.0, -1.0]\n", "controller.B"),  # negative diagonal
        ("[estimator]\nK = [1.0, 0.0, 1.0]\n", "estimator.K"),  # singular
    ],
)
def test_gain_that_is_not_positive_definite_is_refused(tmp_path, text, key):
    error = _refusal(_write(tmp_path, text), key)
    assert "positive definite" in str(error)


def test_non_symmetric_gain_is_refused(tmp_path):
    path = _write(tmp_path, "[controller]\nB = [[1.0, 0.5], [0.0, 1.0]]\n")
    error = _refusal(path, "controller.B")
    assert "symmetric" in str(error)


def test_gain_with_a_short_row_is_refused(tmp_path):
    _refusal(_write(tmp_path, "[controller]\nB = [[1.0, 0.0], [1.0]]\n"), "controller.B[1]")


def test_bound_that_does_not_contain_its_nominal_value_is_refused(tmp_path):
    text = "[camera.nominal]\nfx_px = 800.0\n[camera.bounds]\nfx_px = [492.0, 738.0]\n"
    error = _refusal(_write(tmp_path, text), "camera.bounds.fx_px")
    assert "camera.nominal.fx_px" in str(error)
    text = "[camera.nominal]\nfx_px = 615.0\n[camera.bounds]\nfx_px = [620.0, 700.0]\n"
    _refusal(_write(tmp_path, text), "camera.bounds.fx_px")


def test_mount_bound_component_that_does_not_contain_its_nominal_value_is_refused(tmp_path):
    text = (
        "[camera.nominal]\nmount_xyz_m = [0.0, -0.07, 0.05]\n"
        "[camera.bounds]\nmount_xyz_m = [[-0.02, 0.02], [-0.09, -0.05], [0.0, 0.04]]\n"
    )
    error = _refusal(_write(tmp_path, text), "camera.bounds.mount_xyz_m[2]")
    assert "camera.nominal.mount_xyz_m[2]" in str(error)
    text = (
        "[camera.nominal]\nmount_rpy_rad = [0.0, 0.0, 0.0]\n"
        "[camera.bounds]\nmount_rpy_rad = [[-0.1, 0.1], [0.01, 0.1], [-0.1, 0.1]]\n"
    )
    _refusal(_write(tmp_path, text), "camera.bounds.mount_rpy_rad[1]")


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[camera.bounds]\ncx_px = [350.0, 290.0]\n", "camera.bounds.cx_px"),
        (
            "[workspace]\npoint_box_m = [[-0.45, 0.45], [0.1, -0.55], [-0.05, 0.35]]\n",
            "workspace.point_box_m[1]",
        ),
    ],
)
def test_interval_with_lo_above_hi_is_refused(tmp_path, text, key):
    error = _refusal(_write(tmp_path, text), key)
    assert "lo > hi" in str(error)


@pytest.mark.parametrize("size", [19, 5, 0])
def test_memory_size_below_20_is_refused(tmp_path, size):
    path = _write(tmp_path, f"[estimator]\nmemory_size = {size}\n")
    error = _refusal(path, "estimator.memory_size")
    assert ">= 20" in str(error)


def test_memory_size_20_is_accepted():
    assert config_from_mapping({"estimator": {"memory_size": 20}}).estimator.memory_size == 20


def test_invalid_toml_is_refused(tmp_path):
    path = _write(tmp_path, "[estimator\nmemory_size = = 3\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert isinstance(info.value, VscbfError)
    assert str(path) in str(info.value)
    assert "TOML" in str(info.value)


def test_missing_file_is_refused(tmp_path):
    path = tmp_path / "does_not_exist.toml"
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert isinstance(info.value, VscbfError)
    assert str(path) in str(info.value)
    assert "no such file" in str(info.value)


def test_config_from_mapping_names_the_given_file_and_key():
    with pytest.raises(ConfigError) as info:
        config_from_mapping({"loop": {"rate_hz": -1.0}}, file="somewhere.toml")
    assert isinstance(info.value, VscbfError)
    assert str(info.value).startswith("somewhere.toml: loop.rate_hz:")


def test_operating_limit_above_hardware_limit_is_refused(tmp_path):
    text = "[robot]\noperating_speed_limits_rad_s = [0.6, 0.6, 4.0, 1.2, 1.2, 1.2]\n"
    _refusal(_write(tmp_path, text), "robot.operating_speed_limits_rad_s[2]")


def test_non_finite_number_is_refused(tmp_path):
    _refusal(_write(tmp_path, "[filter]\nd_s_m = nan\n"), "filter.d_s_m")
    _refusal(_write(tmp_path, "[estimator]\ngamma = inf\n"), "estimator.gamma")


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[camera]\nend_effector_frames = 0\n", "camera.end_effector_frames"),
        ("[camera]\nend_effector_tolerance_px = 0.0\n", "camera.end_effector_tolerance_px"),
        ("[camera]\nself_mask_depth_m = -0.1\n", "camera.self_mask_depth_m"),
        ("[filter]\nfov_margin_px = -1.0\n", "filter.fov_margin_px"),
    ],
)
def test_issue_13_keys_are_checked(tmp_path, text, key):
    _refusal(_write(tmp_path, text), key)


def test_the_shipped_configs_measure_y_xi_from_the_fiducial_except_replay():
    from vscbf_service.config import config_dir, load_config

    for name in ("core.toml", "sim.toml", "paper-gains.toml", "ur3-d435i.toml"):
        assert load_config(config_dir() / name).camera.end_effector_fiducial_id == 9, name
    assert load_config(config_dir() / "replay.toml").camera.end_effector_fiducial_id == -1
