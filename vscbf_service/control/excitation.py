"""The excitation: small joint motions about a start pose that make the estimators' samples informative.

Every joint follows a sinusoid with an integer number of cycles over the excitation
period, so the arm is back at its start pose when it ends; a feedback term keeps it on
that path when the safety filter has changed earlier commands. Pure functions of time.
"""

from __future__ import annotations

import math

import numpy as np

EXCITATION_CYCLES = np.array([1.0, 2.0, 3.0, 2.0, 3.0, 1.0])
EXCITATION_PHASE = np.array([0.0, 1.1, 2.3, 0.7, 1.9, 2.9])



def excitation_velocity(t_s: float, amplitude_rad: float, period_s: float) -> np.ndarray:
    """Joint velocities [rad/s] of the excitation over ``period_s``.

    q_j(t) = (a / k_j) (sin(2π k_j t / T + φ_j) − sin φ_j) with integer k_j: every joint
    moves with the same speed amplitude a 2π / T and is back at its start at t = T.
    """
    w = 2 * math.pi * EXCITATION_CYCLES / period_s
    return amplitude_rad / EXCITATION_CYCLES * w * np.cos(w * t_s + EXCITATION_PHASE)


def excitation_offset(t_s: float, amplitude_rad: float, period_s: float) -> np.ndarray:
    """Joint offsets [rad] of the excitation from its start pose (integral of the above)."""
    w = 2 * math.pi * EXCITATION_CYCLES / period_s
    a = amplitude_rad / EXCITATION_CYCLES
    return a * (np.sin(w * t_s + EXCITATION_PHASE) - np.sin(EXCITATION_PHASE))


def excitation_command(
    t_s: float, q: np.ndarray, q_start: np.ndarray, amplitude_rad: float, period_s: float,
    gain_per_s: float = 2.0,
) -> np.ndarray:
    """Excitation reference velocity [rad/s], tracking q_start + offset(t) in joint space.

    The feedback term keeps the excitation on its path when the safety filter has
    changed earlier commands, so such changes do not accumulate into a drift.
    """
    target = q_start + excitation_offset(t_s, amplitude_rad, period_s)
    return excitation_velocity(t_s, amplitude_rad, period_s) + gain_per_s * (target - q)
