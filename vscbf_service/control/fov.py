"""Field-of-view rows (the paper's Assumption 2, enforced; MATH.md §8).

The target's pixel y must stay at least m pixels inside the W x H image. Four barriers,
each ``h = eᵀ y + c₀`` with e a signed unit vector:
``h₁ = u − m``, ``h₂ = W − m − u``, ``h₃ = v − m``, ``h₄ = H − m − v`` [px]. With
``ẏ = A u / ᶜz`` and ``A u = Y(q, u, y) θ`` (MATH.md §4),
``ḣ = eᵀ A u / ᶜz = Σ_b c_b θ_bᵀ P u`` with ``c = [e₁, e₂, −eᵀy] / ᶜz``: the same form as a
VS-CBF row (:mod:`vscbf_service.control.cbf`, with ``2λ(y_O − y_ξ)`` replaced by e and no
depth term), so the filter's exact robust counterpart over the target's θ box applies
unchanged. u = 0 meets every row while the target is inside the margin.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from vscbf_service.control.intervals import IntervalArray

#: the rows' names, in order
FOV_NAMES = ("fov_left", "fov_right", "fov_top", "fov_bottom")
_E = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


class FovTarget(NamedTuple):
    """The target as the field-of-view rows need it: pixel y [px], depth ᶜz [m], its θ box."""

    y_px: np.ndarray
    depth_m: float
    box: IntervalArray


def fov_barriers(y_px: np.ndarray, size_px: tuple[int, int], margin_px: float) -> np.ndarray:
    """H (4,) [px]: the target's distance beyond the margin to the left, right, top and bottom border."""
    w, h = size_px
    offset = np.array([-margin_px, w - margin_px, -margin_px, h - margin_px])
    return np.asarray(_E @ np.asarray(y_px, dtype=float) + offset)


def fov_rate_coefficients(y_px: np.ndarray, depth_m: float) -> np.ndarray:
    """C (4, 3): ḣ_i = Σ_b c_ib θ_bᵀ P u for the four rows (see the module docstring)."""
    y = np.asarray(y_px, dtype=float)
    c = np.empty((4, 3))
    c[:, :2] = _E
    c[:, 2] = -(_E @ y)
    return c / depth_m
