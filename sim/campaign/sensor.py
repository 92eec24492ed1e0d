"""The sensor model: the drawn intrinsics by remapping, pixel noise, D435i-like depth noise and holes."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import cv2
import numpy as np

from sim.campaign.settings import CampaignSettings
from vscbf_service.control import camera_model as cm
from vscbf_service.control.cbf import ObstacleMeasurement
from vscbf_service.control.core import PointMeasurement
from vscbf_service.frame import Frame, Intrinsics

# --------------------------------------------------------------------------- sensor model


def render_focal_px(camera: cm.CameraTruth, size_px: tuple[int, int]) -> float:
    """The rendered (square-pixel, centred) camera's focal length [px] whose view covers the true one's."""
    w, h = size_px
    c_u, c_v = (w - 1) / 2.0, (h - 1) / 2.0
    fu = camera.fx_px * c_u / max(camera.cx_px, w - 1 - camera.cx_px)
    fv = camera.fy_px * c_v / max(camera.cy_px, h - 1 - camera.cy_px)
    return 0.99 * min(fu, fv)


class FrameDistorter:
    """Remaps rendered frames to the true intrinsics and adds D435i-like depth noise and holes.

    The renderer's camera (square pixels, focal ``f_r``, principal point at the centre)
    and the true one share the optical centre and axis, so a frame maps by a pixel
    affinity; z-depth is unchanged.
    """

    def __init__(self, camera: cm.CameraTruth, width: int, height: int, f_r: float,
                 settings: CampaignSettings, rng: np.random.Generator):
        u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
        c_u, c_v = (width - 1) / 2.0, (height - 1) / 2.0
        self.map_u = (c_u + (u - camera.cx_px) * f_r / camera.fx_px).astype(np.float32)
        self.map_v = (c_v + (v - camera.cy_px) * f_r / camera.fy_px).astype(np.float32)
        self.intrinsics = Intrinsics(width, height, camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px)
        self.s = settings
        self.rng = rng

    def __call__(self, frame: Frame) -> Frame:
        """The frame as the true camera would have delivered it."""
        color = cv2.remap(np.asarray(frame.color), self.map_u, self.map_v, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
        depth: np.ndarray = cv2.remap(np.asarray(frame.depth_m), self.map_u, self.map_v, cv2.INTER_NEAREST,
                                      borderMode=cv2.BORDER_REPLICATE)
        s, rng = self.s, self.rng
        sigma = s.depth_noise_a_m + s.depth_noise_b_per_m * depth * depth
        depth = (depth + sigma * rng.standard_normal(depth.shape).astype(np.float32)).astype(np.float32)
        h, w = depth.shape
        depth[rng.uniform(size=depth.shape) < s.hole_fraction] = np.nan
        for _ in range(s.hole_blobs):
            cu, cv = int(rng.integers(0, w)), int(rng.integers(0, h))
            r = int(rng.integers(2, max(3, w // 40)))
            depth[max(cv - r, 0) : cv + r, max(cu - r, 0) : cu + r] = np.nan
        with np.errstate(invalid="ignore"):
            depth[~(depth > 0)] = np.nan
        return Frame(color, depth, self.intrinsics, self.intrinsics, frame.depth_scale_m,
                     frame.device_timestamp_s, frame.host_timestamp_s, frame.frame_number)


def pixel_noise(
    sigma_px: float, size_px: tuple[int, int], rng: np.random.Generator
) -> Callable[[PointMeasurement | None, dict[str, ObstacleMeasurement]],
              tuple[PointMeasurement | None, dict[str, ObstacleMeasurement]]]:
    """Gaussian noise σ [px] on the target's and the obstacles' pixels (kept inside the image)."""
    hi = np.array([size_px[0] - 1.0, size_px[1] - 1.0])

    def noisy(y: np.ndarray) -> np.ndarray:
        return np.asarray(np.clip(y + sigma_px * rng.standard_normal(2), 0.0, hi))

    def apply(target: PointMeasurement | None, obstacles: dict[str, ObstacleMeasurement]) -> tuple[
        PointMeasurement | None, dict[str, ObstacleMeasurement]
    ]:
        t = None if target is None else PointMeasurement(noisy(np.asarray(target.y_px)), target.depth_m)
        obs = {
            k: dataclasses.replace(m, center_px=noisy(np.asarray(m.center_px))) for k, m in obstacles.items()
        }
        return t, obs

    return apply
