"""The task sequence: excitation, servo to y_d1, grasp, servo to y_d2, release, done.

(Module under construction: the settings are shared with the simulation's experiment.)
"""

from __future__ import annotations

from dataclasses import dataclass

#: the paper's desired pixels: grasp (on the object's marker) and place (on the place marker) [px]
Y_D1_PX = (461.0, 460.0)
Y_D2_PX = (359.0, 258.0)


@dataclass(frozen=True)
class TaskSettings:
    """The task's parameters (pixels [px], lengths [m], times [s], speeds [m/s], [rad/s])."""

    y_d1_px: tuple[float, float] = Y_D1_PX
    y_d2_px: tuple[float, float] = Y_D2_PX
    #: a servo phase has converged when ‖Δy‖ < goal_px for hold_s
    goal_px: float = 0.7
    hold_s: float = 0.5
    servo_timeout_s: float = 40.0
    #: the longest a target may stay out of sight in a servo phase before the run aborts
    lost_timeout_s: float = 3.0
    #: speedj's acceleration of the leading axis [rad/s²] and its expiry time [s]
    accel_rad_s2: float = 8.0
    command_time_s: float = 0.1
    #: where the object's top face sits in the tool frame when grasped: the pads (tool z
    #: 0.04..0.10) hold its top 4 cm, so it does not turn in the fingers when the servo tilts
    grasp_depth_in_tool_m: float = 0.06
    pregrasp_height_m: float = 0.06
    lift_m: float = 0.20
    #: gap between the object's bottom and the place pad when released
    release_gap_m: float = 0.008
    retreat_m: float = 0.06
    #: scripted motions: speed caps and the proportional gain [1/s]
    max_speed_m_s: float = 0.06
    max_rate_rad_s: float = 0.5
    move_gain_per_s: float = 2.0
    move_tolerance_m: float = 0.002
    move_timeout_s: float = 8.0
    gripper_s: float = 0.8
    #: a placed object lies within this of the place marker's centre (horizontally)
    place_tolerance_m: float = 0.025
