"""Randomized campaign: the place servo (carrying height to y_d2) over many trials, per arm.

A trial draws (seeded by ``(seed, index)``):

- a true camera anywhere in the box of Assumption 1: intrinsics (fx, fy, cx, cy) and
  mounting (±2 cm, ±5°). MuJoCo renders a square-pixel camera with its principal point
  at the centre, so the scene renders a slightly wider view (:func:`render_focal_px`)
  and every frame is remapped to the drawn intrinsics (:class:`FrameDistorter`);
- the place marker's position and the start pose: tool axis down, the flange 0.28–0.34 m
  up, the marker in view at a random pixel at least 200 px from y_d2;
- the obstacles: with probability ``blocker_probability`` a *blocker*, a post standing
  where the unfiltered arm's fingertips pass (predicted by the kinematic loop through
  the true projection, :func:`sim.kinematic.run_kinematic` with the filter off), its
  top 1–3 cm above their path: the unfiltered gripper would hit it; and one or two
  bystanders away from the path;
- pixel noise on every measured pixel and D435i-like depth noise and holes.

Each trial then runs the excitation and the servo of the place marker to y_d2 for
every arm: ``exact``, ``paper``, ``off`` (the VS-CBF filter modes) and ``ibvs``, the
calibrated classical IBVS baseline (:func:`ibvs_command`: the known camera, the
pseudo-inverse of the point interaction matrix, no safety filter; what ViSP's
``vpServo`` with ``EYEINHAND_L_cVe_eJe`` and Corke's ``IBVS`` class implement).
(The grasp servo to y_d1 from the scene's start pose moves the gripper up and tilts the
camera: no obstacle standing on the table can be in its way, hence the place servo.)

The campaign renders at a reduced resolution (``scale``, default 0.75: 480x360) with the
intrinsics, the image bounds, y_ξ, y_d2 and the gains scaled to match
(:func:`scaled_config`), so that h and the commands are those of the full resolution.

One module per concept: :mod:`~sim.campaign.settings` (what is drawn, the scaled
configuration), :mod:`~sim.campaign.trials` (drawing a trial and its scene),
:mod:`~sim.campaign.sensor` (the sensor model), :mod:`~sim.campaign.ibvs` (the baseline),
:mod:`~sim.campaign.run` (running the trials) and :mod:`~sim.campaign.summary` (the table).
"""

from sim.campaign.ibvs import ibvs_command
from sim.campaign.run import TrialJob, run_campaign, run_trial_arm
from sim.campaign.sensor import FrameDistorter, pixel_noise, render_focal_px
from sim.campaign.settings import (
    ARMS,
    FINGERTIP_IN_TOOL_M,
    OBJECT_PARKED_XY_M,
    SWEEP,
    CampaignSettings,
    scaled_config,
)
from sim.campaign.summary import mark_blocked, markdown_table, summarize
from sim.campaign.trials import Trial, campaign_config, make_trial, solve_ik, trial_scene

__all__ = [
    "ARMS",
    "FINGERTIP_IN_TOOL_M",
    "OBJECT_PARKED_XY_M",
    "SWEEP",
    "CampaignSettings",
    "FrameDistorter",
    "Trial",
    "TrialJob",
    "campaign_config",
    "ibvs_command",
    "make_trial",
    "mark_blocked",
    "markdown_table",
    "pixel_noise",
    "render_focal_px",
    "run_campaign",
    "run_trial_arm",
    "scaled_config",
    "solve_ik",
    "summarize",
    "trial_scene",
]
