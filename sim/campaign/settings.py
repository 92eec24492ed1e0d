"""What a campaign draws and how it runs; its configuration scaled to the rendered resolution."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from vscbf_service.config import VscbfConfig

ARMS = ("exact", "paper", "off", "ibvs")
#: the extra run of every trial that decides whether an obstacle blocks the way: the ``off``
#: arm with the obstacles' collisions disabled, its true clearance measured every physics step
SWEEP = "sweep"
#: where the (unused) object stands in the campaign's scenes [m], out of every view
OBJECT_PARKED_XY_M = (0.5, 0.2)
#: fingertip centre in the tool0 frame [m] (the finger pads end 0.10 m along tool z)
FINGERTIP_IN_TOOL_M = np.array([0.0, 0.0, 0.10])
#: points of the robot's end in the tool0 frame [m]: the finger pads' corners (x ±0.045..0.053,
#: y ±0.012, z 0.04..0.10), the palm's (x ±0.055, y ±0.016, z 0..0.04), the camera housing's
_END_POINTS_IN_TOOL_M = np.array(
    [[sx * x, sy * y, z] for sx in (-1, 1) for sy in (-1, 1)
     for x, y, z in ((0.053, 0.012, 0.10), (0.045, 0.012, 0.10), (0.053, 0.012, 0.04),
                     (0.055, 0.016, 0.04), (0.055, 0.016, 0.0))]
    + [[0.0, 0.0, 0.10], [0.0, 0.0, 0.04]]
    + [[sx * 0.045, -0.074 + sy * 0.0125, 0.024 - 0.0135 + sz * 0.0125]
       for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
)


@dataclass(frozen=True)
class CampaignSettings:
    """What the campaign draws and how it runs (lengths [m], angles [rad], pixels at full resolution)."""

    scale: float = 0.75
    servo_timeout_s: float = 8.0
    #: converged when ‖Δy‖ < goal_px (full-resolution pixels) for hold_s [s]
    goal_px: float = 1.0
    hold_s: float = 0.5
    #: the start: the place marker this far from y_d2 in the image [px], the flange this high [m]
    start_offset_px: float = 200.0
    start_height_m: tuple[float, float] = (0.28, 0.34)
    object_jitter_m: float = 0.03
    blocker_probability: float = 0.8
    #: blocker (a post): radius [m], and how far its top rises above the predicted fingertip path [m]
    blocker_radius_m: tuple[float, float] = (0.021, 0.03)
    blocker_penetration_m: tuple[float, float] = (0.01, 0.03)
    pixel_noise_px: float = 0.3
    #: D435i-like depth noise σ(z) = a + b z² [m] and holes (share of pixels, blobs per frame)
    depth_noise_a_m: float = 0.0008
    depth_noise_b_per_m: float = 0.002
    hole_fraction: float = 0.01
    hole_blobs: int = 3
    #: the excitation's joint amplitude [rad] (smaller than the paper task's: it must not
    #: sweep the region where the blocker stands)
    excitation_amplitude_rad: float = 0.02
    #: the IBVS baseline's gain λ [1/s]
    ibvs_gain_per_s: float = 0.8


# --------------------------------------------------------------------------- configuration scaling


def scaled_config(cfg: VscbfConfig, s: float) -> VscbfConfig:
    """``cfg`` for images scaled by ``s``: pixels, intrinsics and bounds scale; gains compensate.

    Pixels scale by s, so λ → λ/s² keeps h, B → B/s² keeps u = −Âᵀ B Δy (Â scales by
    s), and the pixel rows of K → K/s² keep the estimator's sample error weights.
    """
    if s == 1.0:
        return cfg
    cam = cfg.camera
    n, b = cam.nominal, cam.bounds

    def iv(x: tuple[float, float]) -> tuple[float, float]:
        return (x[0] * s, x[1] * s)

    nominal = dataclasses.replace(
        n, fx_px=n.fx_px * s, fy_px=n.fy_px * s, cx_px=n.cx_px * s, cy_px=n.cy_px * s
    )
    bounds = dataclasses.replace(
        b, fx_px=iv(b.fx_px), fy_px=iv(b.fy_px), cx_px=iv(b.cx_px), cy_px=iv(b.cy_px)
    )
    camera = dataclasses.replace(
        cam, width_px=round(cam.width_px * s), height_px=round(cam.height_px * s),
        end_effector_px=tuple(v * s for v in cam.end_effector_px), nominal=nominal, bounds=bounds,
    )
    K = np.array(cfg.estimator.K)
    K[:2, :] /= s
    K[:, :2] /= s
    B = np.array(cfg.controller.B) / s**2
    return dataclasses.replace(
        cfg,
        camera=camera,
        estimator=dataclasses.replace(cfg.estimator, K=tuple(tuple(r) for r in K.tolist())),
        controller=dataclasses.replace(cfg.controller, B=tuple(tuple(r) for r in B.tolist())),
        filter=dataclasses.replace(cfg.filter, lambda_m_per_px2=cfg.filter.lambda_m_per_px2 / s**2),
    )
