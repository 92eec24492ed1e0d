"""UR RTDE: the wire protocol, a standard-library client, and the control program."""

from drivers.rtde.client import RTDEClient, RTDEClientConfig, RTDEInUseError
from drivers.rtde.control_script import (
    ControlScriptParams,
    RegisterMap,
    render_control_script,
)
from drivers.rtde.secondary import send_script

__all__ = [
    "ControlScriptParams",
    "RTDEClient",
    "RTDEClientConfig",
    "RTDEInUseError",
    "RegisterMap",
    "render_control_script",
    "send_script",
]
