"""Depth aligned to colour in software, and RealSense intrinsics as a :class:`Intrinsics`.

Alignment maps every valid depth pixel to its 3-D point (depth intrinsics, no
distortion: D4xx depth streams are rectified), moves it into the colour camera with
the depth-to-colour extrinsics, and projects it with the colour intrinsics (pinhole;
the colour stream's small distortion is not applied); where several points land on
one colour pixel the nearest wins. Colour pixels that no depth pixel reaches are 0
(invalid), as in librealsense's ``rs.align``.
"""

from __future__ import annotations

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
    colour camera (identity by default).
    """
    v, u = np.nonzero(raw)
    z = raw[v, u].astype(np.float64) * depth_units_m
    pts = np.stack([(u - depth_k.ppx) / depth_k.fx * z, (v - depth_k.ppy) / depth_k.fy * z, z], axis=1)
    if rotation is not None:
        pts = pts @ np.asarray(rotation, dtype=float).T
    if translation_m is not None:
        pts = pts + np.asarray(translation_m, dtype=float)
    out = np.full((color_k.height, color_k.width), np.iinfo(np.uint16).max, dtype=np.uint16)
    front = pts[:, 2] > 0
    pts = pts[front]
    cu = np.rint(color_k.fx * pts[:, 0] / pts[:, 2] + color_k.ppx).astype(np.int64)
    cv = np.rint(color_k.fy * pts[:, 1] / pts[:, 2] + color_k.ppy).astype(np.int64)
    inside = (cu >= 0) & (cu < color_k.width) & (cv >= 0) & (cv < color_k.height)
    units = np.clip(np.rint(pts[inside, 2] / depth_units_m), 1, 65535).astype(np.uint16)
    np.minimum.at(out, (cv[inside], cu[inside]), units)
    out[out == np.iinfo(np.uint16).max] = 0
    return out
