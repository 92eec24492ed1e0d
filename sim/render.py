"""Offscreen RGB-D rendering of the eye-in-hand camera into a :class:`Frame`.

One ``mjr_render`` pass fills the colour and depth buffers, and one
``mjr_readPixels`` reads both. Shadows, reflections and multisampling are off (the
model sets ``offsamples=0``, ``shadowsize=0``): on a CPU (``MUJOCO_GL=egl`` with Mesa)
rendering is the cost of a simulated frame.

Depth: MuJoCo's offscreen buffer uses reversed Z (``mjDEPTH_ZEROFAR``); a buffer value
``b`` becomes the metric z-depth along the optical axis as
``z = d / (b + c)`` with ``c = (f + n)/(2(f − n)) − 1/2``, ``d = f n/(f − n)`` (n, f the
near and far clip planes), the conversion of :class:`mujoco.Renderer` (in float32: b and
c are positive, so nothing cancels). Pixels that hit
nothing (at the far plane) or lie outside the camera's depth range are NaN.

Intrinsics: ``fy = (h/2)/tan(fovy/2)``, ``fx = fy`` (square pixels), principal point
``ppx = (w − 1)/2``, ``ppy = (h − 1)/2`` in pixel-centre coordinates (the centre of
the top-left pixel is (0, 0)): OpenGL's frustum spans the image's outer edges, whose
centre lies half a pixel past the middle pixel index.
"""

from __future__ import annotations

import math
import time
from typing import Any

import mujoco
import numpy as np

from sim.scene import CAMERA_NAME, SceneSpec
from vscbf_service.errors import CameraError
from vscbf_service.frame import Frame, Intrinsics


def camera_intrinsics(model: mujoco.MjModel, camera: str | int, width: int, height: int) -> Intrinsics:
    """Intrinsics of a MuJoCo camera rendered at ``width`` x ``height`` [px]."""
    cam_id = (
        camera if isinstance(camera, int) else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    )
    if cam_id < 0 or cam_id >= model.ncam:
        raise CameraError(f"the model has no camera {camera!r}")
    fovy = math.radians(float(model.cam_fovy[cam_id]))
    f = 0.5 * height / math.tan(0.5 * fovy)
    return Intrinsics(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)


class RgbdRenderer:
    """Renders a MuJoCo camera into :class:`Frame` objects (colour RGB, depth in metres).

    ``depth_range_m`` (near, far) [m] marks depths outside it invalid (NaN), like a
    real sensor's range. Call :meth:`close` (or use ``with``) to free the GL context.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: str = CAMERA_NAME,
        width: int = 640,
        height: int = 480,
        depth_range_m: tuple[float, float] = (0.07, 3.0),
    ):
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise CameraError(
                f"{width}x{height} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}"
            )
        self.model = model
        self.width, self.height = width, height
        self.intrinsics = camera_intrinsics(model, camera, width, height)
        self.depth_range_m = depth_range_m
        try:
            self._gl: Any = mujoco.GLContext(width, height)
            self._gl.make_current()
            self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        except Exception as error:  # backend errors (EGL, GL) become CameraError
            raise CameraError(f"cannot create an offscreen GL context (MUJOCO_GL?): {error}") from error
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        for flag in (
            mujoco.mjtRndFlag.mjRND_SHADOW,
            mujoco.mjtRndFlag.mjRND_REFLECTION,
            mujoco.mjtRndFlag.mjRND_SKYBOX,
            mujoco.mjtRndFlag.mjRND_HAZE,
        ):
            self._scene.flags[flag] = False
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        self._rect = mujoco.MjrRect(0, 0, width, height)
        extent = float(model.stat.extent)
        near = np.float64(np.float32(model.vis.map.znear * extent))
        far = np.float64(np.float32(model.vis.map.zfar * extent))
        self._clip_far_m = float(far)
        c = -(far + near) / (far - near)
        d = -(2.0 * far * near) / (far - near)
        self._c = -0.5 * c - 0.5
        self._d = -0.5 * d
        self._c32, self._d32 = np.float32(self._c), np.float32(self._d)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._depth = np.empty((height, width), dtype=np.float32)
        self._frame_number = 0

    @staticmethod
    def for_scene(model: mujoco.MjModel, scene: SceneSpec) -> RgbdRenderer:
        """Make a renderer with the scene camera's resolution and depth range."""
        cam = scene.camera
        return RgbdRenderer(model, CAMERA_NAME, cam.width_px, cam.height_px, cam.depth_range_m)

    def render(self, data: mujoco.MjData) -> Frame:
        """Render the current state into a new :class:`Frame` (one pass for colour and depth)."""
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self.model,
            data,
            self._option,
            None,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL.value,
            self._scene,
        )
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._rect, self._context)
        color = np.ascontiguousarray(self._rgb[::-1])
        depth = self._metric_depth(self._depth[::-1])
        self._frame_number += 1
        t = float(data.time)
        return Frame(
            color,
            depth,
            self.intrinsics,
            self.intrinsics,
            1.0,
            t,
            time.monotonic(),
            self._frame_number,
        )

    def _metric_depth(self, buffer: np.ndarray) -> np.ndarray:
        # z = d / (b + c) with b, c > 0 (c = n/(f − n)): no cancellation, so float32 keeps
        # the relative precision of the float32 buffer; three passes, no float64 copy
        z = np.add(buffer, self._c32, dtype=np.float32)
        np.divide(self._d32, z, out=z)
        near, far = self.depth_range_m
        far = min(far, 0.999 * self._clip_far_m)
        with np.errstate(invalid="ignore"):
            z[(z < near) | (z > far)] = np.nan
        return z

    def close(self) -> None:
        """Free the GL resources."""
        if getattr(self, "_context", None) is not None:
            self._context.free()
            self._context = None
        if getattr(self, "_gl", None) is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self) -> RgbdRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
