"""The URScript built-in functions that the mock controller implements.

Each is a method of :class:`Builtins` with URScript's parameter names, so that named
arguments (``movej(q, a=1.2, v=0.25)``) bind as on the controller. Motion functions
start a :mod:`sim.mock_robot.motion` and block their thread while it runs; ``sync()``
waits one step; ``sleep(t)`` the steps of ``t``.

:data:`KNOWN_UNIMPLEMENTED` lists URScript built-ins that exist on the controller but
not in the mock: a program that names one compiles (so that ur_rtde's control script,
which names force mode, tool contact, freedrive... in branches it may never take,
starts), and stops with a runtime error saying so when it calls one.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import pinocchio as pin

from sim.mock_robot import motion as mo
from sim.mock_robot.interpreter import Pose, URThread, is_number, to_str, type_name
from sim.mock_robot.urscript import URScriptError, URScriptSyntaxError

if TYPE_CHECKING:
    from sim.mock_robot.backend import BackendState, RobotBackend
    from sim.mock_robot.interpreter import Interpreter
    from sim.mock_robot.registers import Registers

#: URScript built-ins the mock does not implement: calling one stops the program
KNOWN_UNIMPLEMENTED = frozenset(
    """
    enable_external_ft_sensor end_force_mode end_freedrive_mode end_teach_mode force_mode
    freedrive_mode ft_rtde_input_enable get_actual_joint_positions_history
    get_actual_tool_flange_pose get_freedrive_status get_joint_torques get_target_payload
    get_target_payload_cog get_target_payload_inertia get_target_waypoint is_within_safety_limits
    protective_stop servoc set_gravity set_payload set_target_payload set_tcp teach_mode
    tool_contact zero_ftsensor movec movep position_deviation_warning set_payload_mass
    set_payload_cog set_tool_voltage set_analog_out set_standard_analog_out socket_open socket_close
    socket_send_string socket_send_line socket_read_ascii_float socket_read_string
    socket_read_binary_integer socket_send_int socket_send_byte socket_get_var socket_set_var
    get_analog_in get_standard_analog_in get_tool_analog_in get_analog_out set_flag get_flag
    conveyor_pulse_decode encoder_enable_pulse_decode set_runstate_outputs
    set_input_actions_to_default set_safety_mode_transition_hardness get_tcp_force
    force_mode_example get_actual_joint_torques get_controller_temp get_joint_temp
    set_standard_analog_input_domain set_tool_analog_input_domain get_target_joint_accelerations
    get_jacobian get_mass_matrix get_coriolis_and_centrifugal_torques direct_torque
    set_tool_communication set_tool_digital_output_mode set_tool_output_mode rpc_factory
    request_boolean_from_primary_client request_integer_from_primary_client
    request_float_from_primary_client request_string_from_primary_client
    """.split()  # noqa: SIM905
)

_INVALID = object()


class ControllerIO(Protocol):
    """What the built-ins need from the controller."""

    registers: Registers
    backend: RobotBackend
    period_s: float

    def set_standard_digital_out(self, index: int, value: bool) -> None:
        """Drive a standard (or configurable, ``index`` 8-15) digital output."""

    def standard_digital_out(self, index: int) -> bool:
        """Read back a standard (or configurable) digital output."""

    def set_tool_digital_out(self, index: int, value: bool) -> None:
        """Drive a tool digital output."""

    def tool_digital_out(self, index: int) -> bool:
        """Read back a tool digital output."""

    def program_message(self, kind: str, text: str) -> None:
        """A ``textmsg`` or ``popup`` of the program."""

    def set_watchdog(self, variable: str, min_frequency_hz: float, action: str) -> None:
        """``rtde_set_watchdog``."""

    def popup_open(self) -> bool:
        """Whether a blocking popup is still open (``close popup`` closes it)."""


def _num(name: str, value: Any) -> float:
    if not is_number(value):
        raise URScriptError(f"{name} must be a finite number, got {to_str(value)} ({type_name(value)})")
    return float(value)


def _vec(name: str, value: Any, n: int = 6) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n or not all(is_number(v) for v in value):
        raise URScriptError(f"{name} must be {n} finite numbers, got {to_str(value)}")
    return np.array(value, dtype=float)


def _pose(name: str, value: Any) -> np.ndarray:
    return _vec(name, value, 6)


def _T(pose: Sequence[float] | np.ndarray) -> pin.SE3:
    return pin.SE3(pin.exp3(np.asarray(pose[3:6], dtype=float)), np.asarray(pose[:3], dtype=float))


def _from_T(T: pin.SE3) -> Pose:
    return Pose([*np.asarray(T.translation).tolist(), *pin.log3(T.rotation).tolist()])


def _index(name: str, value: Any, n: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < n:
        raise URScriptError(f"{name}: index must be an integer in 0..{n - 1}, got {to_str(value)}")
    return value


class Builtins:
    """The built-ins of one running program, bound to its controller and interpreter."""

    def __init__(self, io: ControllerIO, kinematics: mo.Kinematics, motions: mo.MotionController):
        self.io = io
        self.kin = kinematics
        self.motions = motions
        self.interp: Interpreter | None = None
        self._table: dict[str, Callable[..., Any]] = {}
        for name in dir(self):
            if name.startswith("_u_"):
                self._table[name[3:]] = getattr(self, name)

    def bind(self, interp: Interpreter) -> None:
        """Attach the interpreter whose threads the blocking functions suspend."""
        self.interp = interp

    def knows(self, name: str) -> bool:
        """Whether ``name`` is a URScript built-in (implemented or not)."""
        return name in self._table or name in KNOWN_UNIMPLEMENTED

    @property
    def implemented(self) -> frozenset[str]:
        """The names the mock implements."""
        return frozenset(self._table)

    def lookup(self, name: str, line: int) -> Callable[..., Any]:
        """The callable for ``name``; a compile error if URScript has no such function."""
        fn = self._table.get(name)
        if fn is not None:
            return _checked(name, line, fn)
        if name in KNOWN_UNIMPLEMENTED:
            def unimplemented(*args: Any, **kwargs: Any) -> Any:
                raise URScriptError(f"{name}() is not implemented by the mock controller", line)
            return unimplemented
        raise URScriptSyntaxError(f"name '{name}' is not defined", line)

    # ---- helpers
    @property
    def _state(self) -> BackendState:
        return self.io.backend.state()

    def _run_motion(self, m: mo.Motion) -> None:
        assert self.interp is not None
        self.motions.start(m)
        self.interp.wait_for(m)

    def _joint_target(self, name: str, value: Any) -> np.ndarray:
        """A joint vector, or a pose converted by inverse kinematics near the current target."""
        if isinstance(value, Pose):
            try:
                return self.kin.inverse_pose(value, self._state.target_q_rad)
            except mo.IKError as error:
                raise URScriptError(f"{name}: {error}") from None
        return _vec(name, value)

    # ---- time
    def _u_sync(self) -> None:
        assert self.interp is not None
        self.interp.wait_steps(1)

    def _u_sleep(self, t: Any) -> None:
        seconds = _num("sleep time", t)
        if seconds < 0:
            raise URScriptError(f"sleep time must be >= 0, got {seconds}")
        assert self.interp is not None
        self.interp.wait_steps(max(1, math.ceil(seconds / self.io.period_s - 1e-9)))

    def _u_get_steptime(self) -> float:
        return self.io.period_s

    # ---- messages
    def _u_textmsg(self, s1: Any, s2: Any = "") -> None:
        self.io.program_message("textmsg", to_str(s1) + to_str(s2))

    def _u_popup(self, s: Any, title: Any = "Popup", warning: Any = False, error: Any = False,
                blocking: Any = False) -> None:
        kind = "error" if error else "warning" if warning else "message"
        self.io.program_message("popup", f"{to_str(title)} ({kind}): {to_str(s)}")
        if blocking:
            assert self.interp is not None
            while self.io.popup_open():
                self.interp.wait_steps(1)

    # ---- registers
    def _u_read_input_integer_register(self, address: Any) -> int:
        return self.io.registers.int_in[_index("read_input_integer_register", address, 48)]

    def _u_read_input_float_register(self, address: Any) -> float:
        return self.io.registers.double_in[_index("read_input_float_register", address, 48)]

    def _u_read_input_boolean_register(self, address: Any) -> bool:
        return self.io.registers.bit_in[_index("read_input_boolean_register", address, 128)]

    def _u_read_output_integer_register(self, address: Any) -> int:
        return self.io.registers.int_out[_index("read_output_integer_register", address, 48)]

    def _u_read_output_float_register(self, address: Any) -> float:
        return self.io.registers.double_out[_index("read_output_float_register", address, 48)]

    def _u_read_output_boolean_register(self, address: Any) -> bool:
        return self.io.registers.bit_out[_index("read_output_boolean_register", address, 128)]

    def _u_write_output_integer_register(self, address: Any, value: Any) -> None:
        i = _index("write_output_integer_register", address, 48)
        if not isinstance(value, int) or isinstance(value, bool) or not -(2**31) <= value < 2**31:
            raise URScriptError(f"write_output_integer_register: {to_str(value)} is not a 32-bit integer")
        self.io.registers.int_out[i] = value

    def _u_write_output_float_register(self, address: Any, value: Any) -> None:
        i = _index("write_output_float_register", address, 48)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise URScriptError(f"write_output_float_register: {to_str(value)} is not a number")
        self.io.registers.double_out[i] = float(value)

    def _u_write_output_boolean_register(self, address: Any, value: Any) -> None:
        i = _index("write_output_boolean_register", address, 128)
        self.io.registers.bit_out[i] = bool(value)

    def _u_rtde_set_watchdog(self, variable_name: Any, min_frequency: Any, action: Any = "pause") -> None:
        if not isinstance(variable_name, str):
            raise URScriptError("rtde_set_watchdog: the variable name must be a string")
        hz = _num("rtde_set_watchdog frequency", min_frequency)
        if action not in ("ignore", "pause", "stop"):
            raise URScriptError(f"rtde_set_watchdog: action must be ignore, pause or stop: {to_str(action)}")
        self.io.set_watchdog(variable_name, hz, str(action))

    # ---- digital outputs
    def _u_set_standard_digital_out(self, n: Any, b: Any) -> None:
        self.io.set_standard_digital_out(_index("set_standard_digital_out", n, 8), bool(b))

    def _u_set_digital_out(self, n: Any, b: Any) -> None:
        self.io.set_standard_digital_out(_index("set_digital_out", n, 18), bool(b))

    def _u_set_configurable_digital_out(self, n: Any, b: Any) -> None:
        self.io.set_standard_digital_out(8 + _index("set_configurable_digital_out", n, 8), bool(b))

    def _u_set_tool_digital_out(self, n: Any, b: Any) -> None:
        self.io.set_tool_digital_out(_index("set_tool_digital_out", n, 2), bool(b))

    def _u_get_standard_digital_out(self, n: Any) -> bool:
        return self.io.standard_digital_out(_index("get_standard_digital_out", n, 8))

    def _u_get_digital_out(self, n: Any) -> bool:
        return self.io.standard_digital_out(_index("get_digital_out", n, 18))

    def _u_get_configurable_digital_out(self, n: Any) -> bool:
        return self.io.standard_digital_out(8 + _index("get_configurable_digital_out", n, 8))

    def _u_get_tool_digital_out(self, n: Any) -> bool:
        return self.io.tool_digital_out(_index("get_tool_digital_out", n, 2))

    def _u_get_standard_digital_in(self, n: Any) -> bool:
        _index("get_standard_digital_in", n, 8)
        return False  # nothing is wired to the mock's inputs

    def _u_get_digital_in(self, n: Any) -> bool:
        _index("get_digital_in", n, 18)
        return False

    def _u_get_configurable_digital_in(self, n: Any) -> bool:
        _index("get_configurable_digital_in", n, 8)
        return False

    def _u_get_tool_digital_in(self, n: Any) -> bool:
        _index("get_tool_digital_in", n, 2)
        return False

    # ---- force mode parameters (stored; force mode itself is not implemented)
    def _u_force_mode_set_gain_scaling(self, scaling: Any) -> None:
        value = _num("force_mode_set_gain_scaling", scaling)
        if not 0 <= value <= 2:
            raise URScriptError(f"force_mode_set_gain_scaling: {value} is outside [0, 2]")
        self.force_mode_gain_scaling = value

    def _u_force_mode_set_damping(self, damping: Any) -> None:
        value = _num("force_mode_set_damping", damping)
        if not 0 <= value <= 1:
            raise URScriptError(f"force_mode_set_damping: {value} is outside [0, 1]")
        self.force_mode_damping = value

    # ---- robot state
    def _u_get_actual_joint_positions(self) -> list[float]:
        return list(self._state.q_rad)

    def _u_get_target_joint_positions(self) -> list[float]:
        return list(self._state.target_q_rad)

    def _u_get_actual_joint_speeds(self) -> list[float]:
        return list(self._state.qd_rad_s)

    def _u_get_target_joint_speeds(self) -> list[float]:
        return list(self._state.target_qd_rad_s)

    def _u_get_actual_tcp_pose(self) -> Pose:
        return Pose(self._state.tcp_pose)

    def _u_get_target_tcp_pose(self) -> Pose:
        return Pose(self.kin.pose(self._state.target_q_rad))

    def _u_get_actual_tcp_speed(self) -> list[float]:
        st = self._state
        return (self.kin.jacobian_base(st.q_rad) @ np.asarray(st.qd_rad_s)).tolist()

    def _u_get_target_tcp_speed(self) -> list[float]:
        st = self._state
        J = self.kin.jacobian_base(st.target_q_rad)
        return (J @ np.asarray(st.target_qd_rad_s)).tolist()

    def _u_get_tcp_offset(self) -> Pose:
        return Pose([0.0] * 6)

    def _u_is_steady(self) -> bool:
        return max(abs(v) for v in self._state.qd_rad_s) < mo.REST_RAD_S

    def _u_get_forward_kin(self, q: Any = _INVALID, tcp: Any = _INVALID) -> Pose:
        joints = self._state.target_q_rad if q is _INVALID else _vec("get_forward_kin q", q)
        flange = _T(self.kin.pose(joints))
        if tcp is not _INVALID:
            flange = flange * _T(_pose("get_forward_kin tcp", tcp))
        return _from_T(flange)

    def _u_get_inverse_kin(self, x: Any, qnear: Any = _INVALID, maxPositionError: Any = 1e-10,
                          maxOrientationError: Any = 1e-10, tcp: Any = _INVALID) -> list[float]:
        pose = _pose("get_inverse_kin x", x)
        if tcp is not _INVALID:
            pose = np.asarray(_from_T(_T(pose) * _T(_pose("get_inverse_kin tcp", tcp)).inverse()))
        near = self._state.target_q_rad if qnear is _INVALID else _vec("get_inverse_kin qnear", qnear)
        try:
            q = self.kin.inverse_pose(
                pose.tolist(), near,
                max_position_error_m=_num("maxPositionError", maxPositionError),
                max_orientation_error_rad=_num("maxOrientationError", maxOrientationError),
            )
        except mo.IKError as error:
            raise URScriptError(f"get_inverse_kin: {error}") from None
        return q.tolist()

    def _u_get_inverse_kin_has_solution(self, pose: Any, qnear: Any = _INVALID, maxPositionError: Any = 1e-10,
                                       maxOrientationError: Any = 1e-10, tcp: Any = _INVALID) -> bool:
        try:
            self._u_get_inverse_kin(pose, qnear, maxPositionError, maxOrientationError, tcp)
        except URScriptError:
            return False
        return True

    # ---- motion
    def _u_movej(self, q: Any, a: Any = 1.4, v: Any = 1.05, t: Any = 0, r: Any = 0) -> None:
        acc, vel, time_s = _num("movej a", a), _num("movej v", v), _num("movej t", t)
        _num("movej r", r)
        if acc <= 0 or vel <= 0 or time_s < 0:
            raise URScriptError(f"movej: a and v must be > 0 and t >= 0, got a={acc}, v={vel}, t={time_s}")
        target = self._joint_target("movej q", q)
        q0 = np.array(self._state.target_q_rad)
        distance = float(np.max(np.abs(target - q0)))
        duration = max(mo.trapezoid_duration(distance, vel, acc), time_s)
        self._run_motion(mo.JointPath("movej", q0, target, duration, vel, acc))

    def _u_movel(self, pose: Any, a: Any = 1.2, v: Any = 0.25, t: Any = 0, r: Any = 0) -> None:
        acc, vel, time_s = _num("movel a", a), _num("movel v", v), _num("movel t", t)
        _num("movel r", r)
        if acc <= 0 or vel <= 0 or time_s < 0:
            raise URScriptError(f"movel: a and v must be > 0 and t >= 0, got a={acc}, v={vel}, t={time_s}")
        if isinstance(pose, Pose):
            target = _pose("movel pose", pose).tolist()
        else:  # joint positions: the pose they reach
            target = self.kin.pose(_vec("movel pose", pose))
        try:
            m = mo.LinearPath(self.kin, np.array(self._state.target_q_rad), target, vel, acc, time_s)
        except mo.IKError as error:
            raise URScriptError(f"movel: {error}") from None
        try:
            self._run_motion(m)
        except mo.IKError as error:
            raise URScriptError(f"movel: {error} on the way") from None

    def _u_speedj(self, qd: Any, a: Any = 1.4, t: Any = 0) -> None:
        acc, time_s = _num("speedj a", a), _num("speedj t", t)
        if acc <= 0 or time_s < 0:
            raise URScriptError(f"speedj: a must be > 0 and t >= 0, got a={acc}, t={time_s}")
        self._run_motion(mo.SpeedJ(_vec("speedj qd", qd), acc, time_s, self.io.period_s))

    def _u_speedl(self, xd: Any, a: Any = 1.2, t: Any = 0, aRot: Any = _INVALID) -> None:
        acc, time_s = _num("speedl a", a), _num("speedl t", t)
        if acc <= 0 or time_s < 0:
            raise URScriptError(f"speedl: a must be > 0 and t >= 0, got a={acc}, t={time_s}")
        st = self._state
        twist = self.kin.jacobian_base(st.target_q_rad) @ np.asarray(st.target_qd_rad_s)
        self._run_motion(mo.SpeedL(self.kin, _vec("speedl xd", xd), acc, time_s, self.io.period_s, twist))

    def _u_servoj(self, q: Any, a: Any = 0, v: Any = 0, t: Any = 0.002, lookahead_time: Any = 0.1,
                 gain: Any = 300) -> None:
        time_s = _num("servoj t", t)
        look = _num("servoj lookahead_time", lookahead_time)
        g = _num("servoj gain", gain)
        if time_s <= 0 or not 0.03 <= look <= 0.2 or not 100 <= g <= 2000:
            raise URScriptError(
                f"servoj: t must be > 0, lookahead_time in [0.03, 0.2], gain in [100, 2000];"
                f" got t={time_s}, lookahead_time={look}, gain={g}"
            )
        target = self._joint_target("servoj q", q)
        q0 = np.array(self._state.target_q_rad)
        duration = max(time_s, self.io.period_s)
        self._run_motion(mo.JointPath("servoj", q0, target, duration, 1.0, 1.0, linear=True))

    def _u_stopj(self, a: Any) -> None:
        acc = _num("stopj a", a)
        if acc <= 0:
            raise URScriptError(f"stopj: a must be > 0, got {acc}")
        lead = max(abs(v) for v in self._state.qd_rad_s)
        self._run_motion(mo.Stop("stopj", acc, lead / acc + 0.5, self.io.period_s))

    def _u_stopl(self, a: Any, aRot: Any = _INVALID) -> None:
        acc = _num("stopl a", a)
        if acc <= 0:
            raise URScriptError(f"stopl: a must be > 0, got {acc}")
        st = self._state
        qd = np.asarray(st.qd_rad_s)
        tool_speed = float(np.linalg.norm((self.kin.jacobian_base(st.q_rad) @ qd)[:3]))
        lead = float(np.max(np.abs(qd)))
        stop_s = tool_speed / acc
        joint_decel = lead / stop_s if stop_s > 1e-9 else 10.0
        self._run_motion(mo.Stop("stopl", max(joint_decel, 1e-3), stop_s + 0.5, self.io.period_s))

    # ---- poses and maths
    def _u_pose_trans(self, p_from: Any, p_from_to: Any) -> Pose:
        return _from_T(_T(_pose("pose_trans p_from", p_from)) * _T(_pose("pose_trans p_from_to", p_from_to)))

    def _u_pose_inv(self, p_from: Any) -> Pose:
        return _from_T(_T(_pose("pose_inv", p_from)).inverse())

    def _u_pose_add(self, p_1: Any, p_2: Any) -> Pose:
        a, b = _pose("pose_add p_1", p_1), _pose("pose_add p_2", p_2)
        R = pin.exp3(b[3:]) @ pin.exp3(a[3:])
        return Pose([*(a[:3] + b[:3]).tolist(), *pin.log3(R).tolist()])

    def _u_pose_sub(self, p_to: Any, p_from: Any) -> Pose:
        a, b = _pose("pose_sub p_to", p_to), _pose("pose_sub p_from", p_from)
        R = pin.exp3(a[3:]) @ pin.exp3(b[3:]).T
        return Pose([*(a[:3] - b[:3]).tolist(), *pin.log3(R).tolist()])

    def _u_pose_dist(self, p_from: Any, p_to: Any) -> float:
        a, b = _pose("pose_dist p_from", p_from), _pose("pose_dist p_to", p_to)
        return float(np.linalg.norm(a[:3] - b[:3]))

    def _u_point_dist(self, p_from: Any, p_to: Any) -> float:
        return self._u_pose_dist(p_from, p_to)

    def _u_interpolate_pose(self, p_from: Any, p_to: Any, alpha: Any) -> Pose:
        a, b = _T(_pose("interpolate_pose p_from", p_from)), _T(_pose("interpolate_pose p_to", p_to))
        s = _num("interpolate_pose alpha", alpha)
        R = a.rotation @ pin.exp3(pin.log3(a.rotation.T @ b.rotation) * s)
        p = a.translation + (b.translation - a.translation) * s
        return _from_T(pin.SE3(R, p))

    def _u_norm(self, a: Any) -> float:
        if is_number(a):
            return abs(float(a))
        if isinstance(a, list) and all(is_number(v) for v in a):
            return float(math.sqrt(sum(float(v) ** 2 for v in a)))
        raise URScriptError(f"norm needs a number, list or pose, got {type_name(a)}")

    def _u_normalize(self, v: Any) -> list[float]:
        n = self._u_norm(v)
        if n == 0 or not isinstance(v, list):
            raise URScriptError("normalize needs a non-zero list")
        return [float(x) / n for x in v]

    def _u_sqrt(self, f: Any) -> float:
        x = _num("sqrt", f)
        if x < 0:
            raise URScriptError(f"sqrt of a negative number ({x})")
        return math.sqrt(x)

    def _u_pow(self, base: Any, exponent: Any) -> float:
        try:
            return float(_num("pow base", base) ** _num("pow exponent", exponent))
        except (OverflowError, ZeroDivisionError) as error:
            raise URScriptError(f"pow: {error}") from None

    def _u_log(self, b: Any, f: Any) -> float:
        base, x = _num("log base", b), _num("log f", f)
        if base <= 0 or base == 1 or x <= 0:
            raise URScriptError(f"log({base}, {x}) is undefined")
        return math.log(x, base)

    def _u_sin(self, f: Any) -> float:
        return math.sin(_num("sin", f))

    def _u_cos(self, f: Any) -> float:
        return math.cos(_num("cos", f))

    def _u_tan(self, f: Any) -> float:
        return math.tan(_num("tan", f))

    def _u_asin(self, f: Any) -> float:
        x = _num("asin", f)
        if not -1 <= x <= 1:
            raise URScriptError(f"asin({x}) is undefined")
        return math.asin(x)

    def _u_acos(self, f: Any) -> float:
        x = _num("acos", f)
        if not -1 <= x <= 1:
            raise URScriptError(f"acos({x}) is undefined")
        return math.acos(x)

    def _u_atan(self, f: Any) -> float:
        return math.atan(_num("atan", f))

    def _u_atan2(self, x: Any, y: Any) -> float:
        return math.atan2(_num("atan2 x", x), _num("atan2 y", y))

    def _u_floor(self, f: Any) -> int:
        return math.floor(_num("floor", f))

    def _u_ceil(self, f: Any) -> int:
        return math.ceil(_num("ceil", f))

    def _u_d2r(self, d: Any) -> float:
        return math.radians(_num("d2r", d))

    def _u_r2d(self, r: Any) -> float:
        return math.degrees(_num("r2d", r))

    def _u_random(self) -> float:
        return random.random()

    def _u_get_list_length(self, v: Any) -> int:
        if not isinstance(v, list):
            raise URScriptError(f"get_list_length needs a list, got {type_name(v)}")
        return len(v)

    def _u_to_str(self, val: Any) -> str:
        return to_str(val)

    def _u_str_cat(self, op1: Any, op2: Any) -> str:
        return to_str(op1) + to_str(op2)

    def _u_str_len(self, s: Any) -> int:
        if not isinstance(s, str):
            raise URScriptError("str_len needs a string")
        return len(s)

    def _u_to_num(self, s: Any) -> int | float:
        try:
            text = to_str(s).strip()
            return int(text) if text.lstrip("-").isdigit() else float(text)
        except ValueError:
            raise URScriptError(f"to_num: {to_str(s)!r} is not a number") from None

    def _u_rpy2rotvec(self, rpy_vector: Any) -> list[float]:
        r, p, y = _vec("rpy2rotvec", rpy_vector, 3)
        return pin.log3(pin.rpy.rpyToMatrix(r, p, y)).tolist()

    def _u_rotvec2rpy(self, rotation_vector: Any) -> list[float]:
        return pin.rpy.matrixToRpy(pin.exp3(_vec("rotvec2rpy", rotation_vector, 3))).tolist()

    def _u_binary_list_to_integer(self, l: Any) -> int:  # noqa: E741
        if not isinstance(l, list):
            raise URScriptError("binary_list_to_integer needs a list of booleans")
        return sum(1 << i for i, b in enumerate(l) if b)

    def _u_integer_to_binary_list(self, x: Any) -> list[bool]:
        if not isinstance(x, int):
            raise URScriptError("integer_to_binary_list needs an integer")
        return [bool(x >> i & 1) for i in range(32)]

    def _u_is_thread_running(self, handle: Any) -> bool:
        return isinstance(handle, URThread) and not handle.finished


def _checked(name: str, line: int, fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn a Python argument error into the URScript error of that call, with its line."""

    def call(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except URScriptError as error:
            if not error.line:
                raise URScriptError(error.message, line) from None
            raise
        except TypeError as error:
            raise URScriptError(f"{name}(): wrong arguments ({error})", line) from None
    return call
