"""Depth aligned to colour in software, and RealSense intrinsics as a :class:`Intrinsics`.

Alignment follows librealsense's ``rs.align`` as its x86 wheels compute it (the SSE
path of ``src/proc/sse/sse-align.cpp``), and gives the same pixels: every valid depth
pixel's top-left corner is deprojected (depth intrinsics, pinhole: D4xx depth is
rectified), moved into the colour camera by the depth-to-colour extrinsics and
projected with the colour intrinsics (pinhole: librealsense applies no inverse
Brown-Conrady model when projecting, and the modified Brown-Conrady model, which it
would apply, is not a D4xx colour model), in float32, rounded as ``round(x + 0.5)``.
When the colour image has more pixels per degree than the depth image, each depth
pixel fills the colour pixels up to its bottom-right corner's. The nearest depth wins
where several land on one colour pixel; colour pixels that none reaches are 0
(invalid); the raw depth value is kept (z along the depth camera's axis).
"""

from __future__ import annotations

import math

import numpy as np

from drivers.camera._recording import Distortion, StreamIntrinsics
from vscbf_service.errors import CameraError
from vscbf_service.frame import DistortionModel, Intrinsics

_MODELS = {
    Distortion.none: DistortionModel.NONE,
    Distortion.brown_conrady: DistortionModel.BROWN_CONRADY,
    Distortion.inverse_brown_conrady: DistortionModel.INVERSE_BROWN_CONRADY,
    Distortion.modified_brown_conrady: DistortionModel.MODIFIED_BROWN_CONRADY,
    Distortion.kannala_brandt4: DistortionModel.KANNALA_BRANDT4,
}


def to_intrinsics(k: StreamIntrinsics) -> Intrinsics:
    """The project's :class:`Intrinsics` from recorded ones."""
    model = _MODELS.get(k.model)
    if model is None:
        raise CameraError(f"distortion model {k.model.value!r} has no equivalent in vscbf's Intrinsics")
    c = tuple(float(x) for x in k.coeffs)
    return Intrinsics(k.width, k.height, k.fx, k.fy, k.ppx, k.ppy, model, (c[0], c[1], c[2], c[3], c[4]))


def same_geometry(a: Intrinsics, b: Intrinsics) -> bool:
    """True when two streams share size and pinhole parameters (already aligned)."""
    return (a.width, a.height, a.fx, a.fy, a.ppx, a.ppy) == (b.width, b.height, b.fx, b.fy, b.ppx, b.ppy)


def _pixels_per_degree(k: Intrinsics) -> tuple[float, float]:
    """Pixels per degree of field of view along x and y (librealsense's ``rs2_fov``)."""
    fov_x = math.degrees(math.atan2(k.ppx + 0.5, k.fx) + math.atan2(k.width - (k.ppx + 0.5), k.fx))
    fov_y = math.degrees(math.atan2(k.ppy + 0.5, k.fy) + math.atan2(k.height - (k.ppy + 0.5), k.fy))
    return k.width / fov_x, k.height / fov_y


#: the largest colour-pixel footprint of one depth pixel that is filled [px] (bounds the loop)
MAX_FOOTPRINT_PX = 8


def align_depth_to_color(
    raw: np.ndarray,
    depth_units_m: float,
    depth_k: Intrinsics,
    color_k: Intrinsics,
    rotation: np.ndarray | None = None,
    translation_m: np.ndarray | None = None,
) -> np.ndarray:
    """Raw depth (uint16, colour's size) seen from the colour camera.

    ``raw`` is the (h, w) depth image in units of ``depth_units_m`` [m];
    ``rotation`` (3x3) and ``translation_m`` (3,) [m] take depth-camera points into the
    colour camera (identity by default). As librealsense does, each depth pixel fills
    the colour pixels between the projections of its top-left and bottom-right corners
    (so a colour image finer than the depth image has no holes) with its own raw value.
    """
    # float32 throughout, as librealsense computes: footprint edges then round alike
    f4 = np.float32
    v, u = np.nonzero(raw)
    values = raw[v, u]
    z = values.astype(f4) * f4(depth_units_m)
    R = np.eye(3, dtype=f4) if rotation is None else np.asarray(rotation, dtype=f4)
    t = np.zeros(3, dtype=f4) if translation_m is None else np.asarray(translation_m, dtype=f4)
    uf, vf = u.astype(f4), v.astype(f4)

    def to_color(du: float, dv: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = (uf + f4(du) - f4(depth_k.ppx)) / f4(depth_k.fx) * z
        y = (vf + f4(dv) - f4(depth_k.ppy)) / f4(depth_k.fy) * z
        px = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
        py = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
        pz = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            cu = (px / pz) * f4(color_k.fx) + f4(color_k.ppx)
            cv = (py / pz) * f4(color_k.fy) + f4(color_k.ppy)
        # librealsense's SSE path (the x86 wheels): _mm_cvtps_epi32(x + 0.5), round half to even
        return np.rint(cu + f4(0.5)), np.rint(cv + f4(0.5)), pz

    u0, v0, z0 = to_color(-0.5, -0.5)
    (depth_x, depth_y), (color_x, color_y) = _pixels_per_degree(depth_k), _pixels_per_degree(color_k)
    if depth_x < color_x or depth_y < color_y:  # colour is finer: fill each depth pixel's footprint
        u1, v1, _ = to_color(0.5, 0.5)
    else:
        u1, v1 = u0, v0
    lo_u, hi_u = np.minimum(u0, u1), np.maximum(u0, u1)
    lo_v, hi_v = np.minimum(v0, v1), np.maximum(v0, v1)
    keep = (
        (z0 > 0)
        & np.isfinite(lo_u + hi_u + lo_v + hi_v)
        & (hi_u >= 0)
        & (lo_u < color_k.width)
        & (hi_v >= 0)
        & (lo_v < color_k.height)
    )
    lo_u, hi_u, lo_v, hi_v = lo_u[keep], hi_u[keep], lo_v[keep], hi_v[keep]
    units = values[keep]  # librealsense keeps the depth camera's value
    width = np.minimum(hi_u - lo_u, MAX_FOOTPRINT_PX).astype(np.int64)
    height = np.minimum(hi_v - lo_v, MAX_FOOTPRINT_PX).astype(np.int64)
    lo_u, lo_v = lo_u.astype(np.int64), lo_v.astype(np.int64)
    empty = np.iinfo(np.uint16).max
    out = np.full((color_k.height, color_k.width), empty, dtype=np.uint16)
    for dv in range(int(height.max(initial=0)) + 1):
        for du in range(int(width.max(initial=0)) + 1):
            m = (du <= width) & (dv <= height)
            cu, cv = lo_u[m] + du, lo_v[m] + dv
            inside = (cu >= 0) & (cu < color_k.width) & (cv >= 0) & (cv < color_k.height)
            np.minimum.at(out, (cv[inside], cu[inside]), units[m][inside])
    out[out == empty] = 0
    return out
