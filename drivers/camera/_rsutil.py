"""librealsense's camera geometry and depth processing, in float32 as it computes them.

Written from librealsense's definitions (``rs2_project_point_to_pixel``,
``rs2_deproject_pixel_to_point`` and ``rs2_transform_point_to_point`` in
``src/rs.cpp``; the point cloud of ``src/proc/sse/sse-pointcloud.cpp`` and
``src/proc/occlusion-filter.cpp``, the path its x86 wheels take; the colorizer of
``src/proc/colorizer.{h,cpp}``), for :mod:`.rsbag`'s pyrealsense2-like surface.
Every function takes numpy arrays (or scalars) and evaluates librealsense's float32
expressions in the same order, so that results agree with pyrealsense2 to the last
bit where the C code is plain float arithmetic (its transcendental functions, in
double, may differ by an ulp).

Distortion models are librealsense's :class:`~._recording.Distortion`; extrinsics
are ``(rotation, translation)`` with the rotation as 9 numbers in librealsense's
column-major order.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from drivers.camera._recording import Distortion

F4 = np.float32
_EPS = F4(np.finfo(np.float32).eps)


def _f(x: object) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


def project(
    model: Distortion,
    coeffs: Sequence[float],
    fx: float,
    fy: float,
    ppx: float,
    ppy: float,
    point: tuple[ArrayLike, ArrayLike, ArrayLike],
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel ``(u, v)`` [px] of camera points ``(x, y, z)`` [m] (``rs2_project_point_to_pixel``)."""
    c = [F4(k) for k in coeffs]
    px, py, pz = (_f(a) for a in point)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        x, y = px / pz, py / pz
        if model in (Distortion.modified_brown_conrady, Distortion.inverse_brown_conrady):
            r2 = x * x + y * y
            f = F4(1) + c[0] * r2 + c[1] * r2 * r2 + c[4] * r2 * r2 * r2
            x, y = x * f, y * f
            dx = x + F4(2) * c[2] * x * y + c[3] * (r2 + F4(2) * x * x)
            dy = y + F4(2) * c[3] * x * y + c[2] * (r2 + F4(2) * y * y)
            x, y = dx, dy
        elif model is Distortion.brown_conrady:
            r2 = x * x + y * y
            f = F4(1) + c[0] * r2 + c[1] * r2 * r2 + c[4] * r2 * r2 * r2
            dx = x * f + F4(2) * c[2] * x * y + c[3] * (r2 + F4(2) * x * x)
            dy = y * f + F4(2) * c[3] * x * y + c[2] * (r2 + F4(2) * y * y)
            x, y = dx, dy
        elif model is Distortion.ftheta:
            r = np.maximum(np.sqrt(x * x + y * y), _EPS)
            # C: (float)(1.0f / k0 * atan(2 * r * tan(k0 / 2.0f))), the atan and tan in double
            inner = np.arctan(2 * r.astype(np.float64) * np.tan(np.float64(c[0] / F4(2))))
            rd = (np.float64(F4(1) / c[0]) * inner).astype(np.float32)
            x, y = x * (rd / r), y * (rd / r)
        elif model is Distortion.kannala_brandt4:
            r = np.maximum(np.sqrt(x * x + y * y), _EPS)
            theta = np.arctan(r.astype(np.float64)).astype(np.float32)
            t2 = theta * theta
            series = F4(1) + t2 * (c[0] + t2 * (c[1] + t2 * (c[2] + t2 * c[3])))
            rd = theta * series
            x, y = x * (rd / r), y * (rd / r)
        return x * F4(fx) + F4(ppx), y * F4(fy) + F4(ppy)


def deproject(
    model: Distortion,
    coeffs: Sequence[float],
    fx: float,
    fy: float,
    ppx: float,
    ppy: float,
    pixel: tuple[ArrayLike, ArrayLike],
    depth: ArrayLike,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera point ``(x, y, z)`` [m] of pixel ``(u, v)`` at ``depth`` [m] (``rs2_deproject_pixel_to_point``).

    The inverse Brown-Conrady and Brown-Conrady models are inverted by librealsense's
    ten fixed-point iterations; Kannala-Brandt by at most four Newton steps.
    """
    c = [F4(k) for k in coeffs]
    u, v = _f(pixel[0]), _f(pixel[1])
    z = _f(depth)
    x = (u - F4(ppx)) / F4(fx)
    y = (v - F4(ppy)) / F4(fy)
    xo, yo = x, y
    distorted = any(abs(k) >= _EPS for k in c)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if distorted and model is Distortion.inverse_brown_conrady:
            for _ in range(10):
                r2 = x * x + y * y
                icdist = F4(1) / (F4(1) + ((c[4] * r2 + c[1]) * r2 + c[0]) * r2)
                xq, yq = x / icdist, y / icdist
                delta_x = F4(2) * c[2] * xq * yq + c[3] * (r2 + F4(2) * xq * xq)
                delta_y = F4(2) * c[3] * xq * yq + c[2] * (r2 + F4(2) * yq * yq)
                x, y = (xo - delta_x) * icdist, (yo - delta_y) * icdist
        elif distorted and model is Distortion.brown_conrady:
            for _ in range(10):
                r2 = x * x + y * y
                icdist = F4(1) / (F4(1) + ((c[4] * r2 + c[1]) * r2 + c[0]) * r2)
                delta_x = F4(2) * c[2] * x * y + c[3] * (r2 + F4(2) * x * x)
                delta_y = F4(2) * c[3] * x * y + c[2] * (r2 + F4(2) * y * y)
                x, y = (xo - delta_x) * icdist, (yo - delta_y) * icdist
        if model is Distortion.kannala_brandt4:
            rd = np.maximum(np.sqrt(x * x + y * y), _EPS)
            theta, theta2 = rd, rd * rd
            done = np.zeros(np.shape(rd), dtype=bool)
            for _ in range(4):
                f = theta * (F4(1) + theta2 * (c[0] + theta2 * (c[1] + theta2 * (c[2] + theta2 * c[3])))) - rd
                done = done | (np.abs(f) < _EPS)
                df = F4(1) + theta2 * (
                    F4(3) * c[0] + theta2 * (F4(5) * c[1] + theta2 * (F4(7) * c[2] + F4(9) * theta2 * c[3]))
                )
                theta = np.where(done, theta, theta - f / df).astype(np.float32)
                theta2 = theta * theta
            r = np.tan(theta.astype(np.float64)).astype(np.float32)
            x, y = x * (r / rd), y * (r / rd)
        elif model is Distortion.ftheta:
            rd = np.maximum(np.sqrt(x * x + y * y), _EPS)
            if abs(c[0]) < _EPS:
                r = np.zeros_like(rd)
            else:
                r = (
                    np.tan(np.float64(c[0]) * rd.astype(np.float64))
                    / np.arctan(2 * np.tan(np.float64(c[0] / F4(2))))
                ).astype(np.float32)
            x, y = x * (r / rd), y * (r / rd)
    return z * x, z * y, z * np.ones_like(x)


def transform(
    rotation: Sequence[float], translation: Sequence[float], point: tuple[ArrayLike, ArrayLike, ArrayLike]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``rs2_transform_point_to_point``: ``R p + t`` with R column-major, as librealsense sums."""
    r = [F4(k) for k in rotation]
    t = [F4(k) for k in translation]
    x, y, z = (_f(a) for a in point)
    return (
        r[0] * x + r[3] * y + r[6] * z + t[0],
        r[1] * x + r[4] * y + r[7] * z + t[1],
        r[2] * x + r[5] * y + r[8] * z + t[2],
    )


def fov(width: int, height: int, fx: float, fy: float, ppx: float, ppy: float) -> tuple[float, float]:
    """Horizontal and vertical field of view [deg] (``rs2_fov``)."""
    half = F4(0.5)
    fov_x = (np.arctan2(F4(ppx) + half, F4(fx)) + np.arctan2(F4(width) - (F4(ppx) + half), F4(fx))) * F4(
        57.2957795
    )
    fov_y = (np.arctan2(F4(ppy) + half, F4(fy)) + np.arctan2(F4(height) - (F4(ppy) + half), F4(fy))) * F4(
        57.2957795
    )
    return float(F4(fov_x)), float(F4(fov_y))


# ----------------------------------------------------------------------- point cloud


def vertices(
    raw: np.ndarray, units_m: float, model: Distortion, coeffs: Sequence[float], fx: float, fy: float,
    ppx: float, ppy: float,
) -> np.ndarray:  # fmt: skip
    """(h*w, 3) float32 points [m] of a raw Z16 image, as librealsense's SSE point cloud.

    Each pixel's ray is ``((u - ppx) / fx, (v - ppy) / fy)`` (with the forward
    inverse-Brown-Conrady terms when the depth stream has that model, as librealsense
    does; other models are taken as rectified), times the depth ``raw * units``.
    """
    h, w = raw.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    x = (u - F4(ppx)) / F4(fx)
    y = (v - F4(ppy)) / F4(fy)
    if model is Distortion.inverse_brown_conrady:
        c = [F4(k) for k in coeffs]
        r2 = x * x + y * y
        f = F4(1) + c[0] * r2 + c[1] * r2 * r2 + c[4] * r2 * r2 * r2
        ux = x * f + F4(2) * c[2] * x * y + c[3] * (r2 + F4(2) * x * x)
        uy = y * f + F4(2) * c[3] * x * y + c[2] * (r2 + F4(2) * y * y)
        x, y = ux, uy
    z = raw.astype(np.float32) * F4(units_m)
    out = np.empty((h * w, 3), dtype=np.float32)
    out[:, 0] = (z * x).ravel()
    out[:, 1] = (z * y).ravel()
    out[:, 2] = z.ravel()
    return out


def texture_pixels(
    points: np.ndarray,
    model: Distortion,
    coeffs: Sequence[float],
    fx: float,
    fy: float,
    ppx: float,
    ppy: float,
    rotation: Sequence[float],
    translation: Sequence[float],
) -> np.ndarray:
    """(n, 2) float32 pixels [px] of ``points`` in the other stream, as librealsense's SSE path.

    Its projection differs from ``rs2_project_point_to_pixel``: Brown-Conrady takes the
    tangential terms at the undistorted point, every other model except none is
    treated as (inverse) Brown-Conrady; points with z = 0 map to (0, 0).
    """
    c = [F4(k) for k in coeffs]
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r = [F4(k) for k in rotation]
    t = [F4(k) for k in translation]
    p_x = r[0] * x + (r[3] * y + (r[6] * z + t[0]))
    p_y = r[1] * x + (r[4] * y + (r[7] * z + t[1]))
    p_z = r[2] * x + (r[5] * y + (r[8] * z + t[2]))
    with np.errstate(divide="ignore", invalid="ignore"):
        p_x = p_x / p_z
        p_y = p_y / p_z
    if model is not Distortion.none:
        r2 = p_x * p_x + p_y * p_y
        r3 = c[1] * (r2 * r2) + c[4] * (r2 * (r2 * r2))
        f = F4(1) + (c[0] * r2 + r3)
        x_f, y_f = p_x * f, p_y * f
        brown = model is Distortion.brown_conrady
        xd, yd = (p_x, p_y) if brown else (x_f, y_f)
        r4 = c[3] * (r2 + F4(2) * (xd * xd))
        d_x = x_f + (F4(2) * (c[2] * (xd * yd)) + r4)
        r5 = c[2] * (r2 + F4(2) * (yd * yd))
        d_y = y_f + (F4(2) * (c[3] * (xd * yd)) + r5)
        p_x, p_y = d_x, d_y
    valid = z != 0
    out = np.zeros((len(points), 2), dtype=np.float32)
    out[:, 0] = np.where(valid, p_x * F4(fx) + F4(ppx), F4(0))
    out[:, 1] = np.where(valid, p_y * F4(fy) + F4(ppy), F4(0))
    return out


#: the occlusion filter's depth step [m] and dilation [px] (librealsense's monotonic scan)
OCCLUSION_Z_STEP_M = F4(0.1)


def occlusion_invalidate(points: np.ndarray, pixels: np.ndarray, width: int, height: int) -> None:
    """Zero, in place, the points that the colour camera cannot see (horizontal monotonic scan).

    Along each row, a point whose colour column is left of the rightmost one so far
    (or on it, and more than 0.1 m behind) is occluded; the point after an occluded
    one is zeroed too (one pixel of dilation). Rows are scanned together, column by
    column.
    """
    pts = points.reshape(height, width, 3)
    px = pixels[:, 0].reshape(height, width)
    max_in_line = np.full(height, F4(-1))
    max_z = np.zeros(height, dtype=np.float32)
    dilation = np.zeros(height, dtype=np.int32)
    for col in range(width):
        z = pts[:, col, 2]
        x = px[:, col]
        live = z != 0
        occluded = live & ((x < max_in_line) | ((x == max_in_line) & ((z - max_z) > OCCLUSION_Z_STEP_M)))
        visible = live & ~occluded
        max_in_line = np.where(visible, x, max_in_line)
        max_z = np.where(visible, z, max_z)
        dilated = visible & (dilation > 0)
        dilation = np.where(occluded, 1, np.where(dilated, dilation - 1, dilation))
        pts[occluded | dilated, col] = 0


def texture_is_vertical(translation: Sequence[float]) -> bool:
    """Whether librealsense scans for occlusion vertically (colour above or below depth)."""
    return bool(F4(translation[0]) < F4(0.001) and F4(translation[1]) > F4(0.01))


# ----------------------------------------------------------------------- colorizer

#: librealsense's Jet map, the colorizer's default (colour scheme 0): keys evenly over [0, 1]
JET = ((0, 0, 255), (0, 255, 255), (255, 255, 0), (255, 0, 0), (50, 0, 0))
_MAP_STEPS = 4000


def color_map_table(colors: Sequence[tuple[int, int, int]], steps: int = _MAP_STEPS) -> np.ndarray:
    """(steps + 1, 3) float32 colours of a map, librealsense's cached linear interpolation."""
    keys = [F4(i) / F4(len(colors) - 1) for i in range(len(colors))]
    lo_key, hi_key = keys[0], keys[-1]
    table = np.empty((steps + 1, 3), dtype=np.float32)
    for i in range(steps + 1):
        t = F4(i) / F4(steps)
        value = lo_key + t * (hi_key - lo_key)
        if value in keys:
            table[i] = colors[keys.index(value)]
            continue
        upper = next(j for j, k in enumerate(keys) if k > value)
        lower = upper - 1
        s = (value - keys[lower]) / (keys[upper] - keys[lower])
        a, b = np.array(colors[lower], np.float32), np.array(colors[upper], np.float32)
        table[i] = b * s + a * (F4(1) - s)
    return table


_JET_TABLE: np.ndarray | None = None


def colorize_equalized(raw: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8 RGB of a raw Z16 image: the colorizer at its defaults.

    Histogram equalisation over the valid (non-zero) pixels, the Jet map; invalid
    pixels black.
    """
    global _JET_TABLE
    if _JET_TABLE is None:
        _JET_TABLE = color_map_table(JET)
    hist = np.bincount(raw.ravel(), minlength=0x10000).astype(np.int64)
    hist[1:] = np.cumsum(hist[1:])  # cumulative over [1, 0xFFFF]; 0 stays apart
    total = F4(hist[0xFFFF])
    with np.errstate(divide="ignore", invalid="ignore"):
        f = hist[raw].astype(np.float32) / total
    t = np.clip(np.nan_to_num(f, nan=0.0), F4(0), F4(1))
    index = (t * F4(len(_JET_TABLE) - 1)).astype(np.int64)
    out = _JET_TABLE[index].astype(np.uint8)
    out[raw == 0] = 0
    return out
