"""The configuration: typed sections (the schema) and their loading from TOML.

The schema (:mod:`~vscbf_service.config.schema`, :mod:`~vscbf_service.config.telemetry`)
is plain frozen dataclasses and imports no runtime module; :mod:`~vscbf_service.config.loading`
reads TOML files into it and refuses bad values with the file and the dotted key.
"""

from vscbf_service.config.loading import config_dir, config_from_mapping, load_config
from vscbf_service.config.schema import (
    CameraBoundsConfig,
    CameraConfig,
    CameraPhysicalConfig,
    ControllerConfig,
    EstimatorConfig,
    FilterConfig,
    Gain,
    Interval,
    Intervals,
    IntList,
    LoopConfig,
    RobotConfig,
    RtdeConfig,
    ServiceConfig,
    StrList,
    TaskConfig,
    Vector,
    VscbfConfig,
    WorkspaceConfig,
    gain_matrix,
)
from vscbf_service.config.telemetry import TelemetryConfig

__all__ = [
    "CameraBoundsConfig",
    "CameraConfig",
    "CameraPhysicalConfig",
    "ControllerConfig",
    "EstimatorConfig",
    "FilterConfig",
    "Gain",
    "IntList",
    "Interval",
    "Intervals",
    "LoopConfig",
    "RobotConfig",
    "RtdeConfig",
    "ServiceConfig",
    "StrList",
    "TaskConfig",
    "TelemetryConfig",
    "Vector",
    "VscbfConfig",
    "WorkspaceConfig",
    "config_dir",
    "config_from_mapping",
    "gain_matrix",
    "load_config",
]
