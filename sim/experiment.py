"""The paper's task in the rendered simulation: grasp the object, carry it, place it.

Every control cycle (``cfg.loop.rate_hz``, 30 Hz): render the eye-in-hand RGB-D
camera, perceive the markers, run :meth:`ControlCore.step` with every visible
obstacle, send the command through :class:`~sim.sim_robot.SimRobot` (``speedj``), and
advance the physics by one period. The safety filter is active in every phase; the
scripted motions pass through it as reference velocities.

The task is the service's own: :class:`vscbf_service.task.sequencer.TaskSequencer` decides every
cycle of :func:`run_paper_task` (``ClosedLoop.cycle(..., plan_with=sequencer)``), phase by
phase:

1. ``excite``: joint motions around the start pose (``vscbf_service.control.excitation``)
   fill the estimators' sample memories.
2. ``servo_grasp``: servo the object's marker to y_d1 = [461, 460] (27a).
3. ``approach``: a scripted Cartesian approach. The marker's centre is back-projected
   with its measured depth and the *nominal* camera (the controller's own belief; no
   ground truth), and the flange is moved, tool axis vertical and the fingers aligned
   with the marker's edges, first above and then around the object.
4. ``grasp``: close the gripper; ``lift``: straight up.
5. ``excite_place``: the target estimator is reset and the place marker becomes the
   target, measured during small joint motions; ``servo_place``: servoed to
   y_d2 = [359, 258].
6. ``lower``: a scripted approach that puts the object's bottom just above the
   place marker (back-projected like in 3); ``release``: open; ``retreat``: up.

The campaign (``sim.campaign``) drives :meth:`ClosedLoop.excite` and
:meth:`ClosedLoop.servo` directly for its place servo.

A cycle whose measurement the core refuses, or whose step fails, commands zero
velocity (fail closed) and is recorded with its reason.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.closed_loop import ClosedLoop, ExperimentSettings, LoopStats, ServoResult, frame_costs
from sim.contacts import ContactCounter
from sim.scene import SceneSpec, load_scene
from vscbf_service.config import VscbfConfig, config_dir, load_config
from vscbf_service.errors import VscbfError
from vscbf_service.record.run_record import RECORD_FILE
from vscbf_service.task.sequencer import TaskSequencer

#: the gain presets: the project's tuned defaults and the paper's experiment gains
PRESETS = {"tuned": "core.toml", "paper": "paper-gains.toml"}


def preset_config(name: str) -> VscbfConfig:
    """The configuration of a gain preset (``tuned`` or ``paper``)."""
    if name not in PRESETS:
        raise VscbfError(f"unknown gain preset {name!r} (known: {', '.join(sorted(PRESETS))})")
    return load_config(config_dir() / PRESETS[name])


def with_mode(cfg: VscbfConfig, mode: str) -> VscbfConfig:
    """``cfg`` with the safety filter's mode replaced (exact, paper, off)."""
    if mode not in ("exact", "paper", "off"):
        raise VscbfError(f"unknown filter mode {mode!r} (known: exact, paper, off)")
    return dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, mode=mode))  # type: ignore[arg-type]


# --------------------------------------------------------------------------- the task


@dataclass
class TaskResult:
    """The outcome of the whole grasp-and-place task."""

    summary: dict[str, object]
    record_path: Path | None


def run_paper_task(
    cfg: VscbfConfig,
    spec: SceneSpec | None = None,
    *,
    out_dir: Path | None = None,
    settings: ExperimentSettings | None = None,
) -> TaskResult:
    """Run the grasp-and-place task; write ``record.jsonl`` into ``out_dir`` if given."""
    spec = spec if spec is not None else load_scene("paper")
    s = settings or ExperimentSettings()
    record = out_dir / RECORD_FILE if out_dir is not None else None
    loop = ClosedLoop(cfg, spec, record_path=record, settings=s)
    task = TaskSequencer(dataclasses.replace(cfg, task=s), loop.kin, loop.size_px)
    task.features = loop.features  # one tracker: the ground truth follows the task's corner
    wall0 = time.perf_counter()
    # every phase has its own time-out; this bounds the whole run on top of them
    limit_s = cfg.loop.excitation_s + s.place_excitation_s + 2 * s.servo_timeout_s + 6 * s.move_timeout_s + 10
    try:
        calibration = loop.calibrate_end_effector()
        while not task.finished and loop.sim.time_s < limit_s:
            loop.cycle("", plan_with=task)
        for _ in range(max(1, round(0.3 / loop.dt))):  # settle with the arm held still
            loop.cycle("done", u_reference=np.zeros(6))
    finally:
        wall = time.perf_counter() - wall0
        loop.robot.stopj(s.accel_rad_s2)
        loop.close()
    failure = task.failure if task.phase != "done" else ""
    if not task.finished:
        failure = f"{task.phase}: not done within {limit_s:g} s"
    placed = task.phase == "done" and _is_placed(loop)
    nan = (math.nan, math.nan)
    grasp_err, grasp_t = task.servo_results.get("servo_grasp", nan)
    place_err, place_t = task.servo_results.get("servo_place", nan)
    grasp = ServoResult("servo_grasp" in task.servo_results, grasp_err, grasp_t, "")
    place = ServoResult("servo_place" in task.servo_results, place_err, place_t, "")
    st = loop.stats
    errors = [e for e in (grasp.final_error_px, place.final_error_px) if not math.isnan(e)]
    summary: dict[str, object] = {
        "mode": cfg.filter.mode,
        "min_h": st.min_h,
        "min_clearance_m": st.min_clearance_m,
        "final_pixel_error_px": max(errors) if len(errors) == 2 else math.inf,
        "final_pixel_error_grasp_px": grasp.final_error_px,
        "final_pixel_error_place_px": place.final_error_px,
        "converged": grasp.converged and place.converged,
        "placed": placed,
        "collisions": loop.contacts.episodes,
        "collision_steps": loop.contacts.steps_in_contact,
        "unprotected_contact_cycles": st.unprotected_cycles,
        "time_to_goal_grasp_s": grasp.time_to_goal_s,
        "time_to_goal_place_s": place.time_to_goal_s,
        "sim_time_s": loop.sim.time_s,
        "wall_time_s": wall,
        "realtime_factor": loop.sim.time_s / wall if wall > 0 else math.nan,
        "cycles": st.cycles,
        "failed_cycles": st.failed_cycles,
        "failure_reasons": st.reasons,
        "failure": failure,
        "per_frame_median_ms": frame_costs(st),
        "finding": _finding(st, loop.contacts),
        "end_effector_px": calibration.y_px,
        "end_effector_spread_px": calibration.spread_px,
        "end_effector_source": "given" if loop.end_effector.fiducial_id < 0 else "fiducial",
        "end_effector_slipped_cycles": loop.slipped_cycles,
        **object_placement(loop),
    }
    return TaskResult(summary, record)


def _finding(st: LoopStats, contacts: ContactCounter) -> str:
    if st.unprotected_cycles or (contacts.episodes and st.min_h >= 0.0):
        return (
            "h >= 0 held in every cycle with a contact, yet the true clearance reached zero: "
            "geometry that the paper's h (a disc about y_xi and the depth margin d_s) does not protect"
        )
    return ""


def object_placement(loop: ClosedLoop) -> dict[str, float]:
    """Where the object is: distance to the place marker [m], centre height [m], tilt [deg]."""
    R, p = loop.sim.body_pose("object")
    _, pad = loop.sim.body_pose("place")
    return {
        "object_to_place_m": float(np.linalg.norm(p[:2] - pad[:2])),
        "object_height_m": float(p[2] - loop.spec.table.top_z_m),
        "object_tilt_deg": math.degrees(math.acos(min(1.0, max(-1.0, float(R[2, 2]))))),
    }


def _is_placed(loop: ClosedLoop) -> bool:
    """The object rests upright on the table (or pad) within the tolerance of the place marker."""
    where = object_placement(loop)
    upright = where["object_tilt_deg"] < 10.0
    resting = abs(where["object_height_m"] - loop.spec.object.size_m[2] / 2) < 0.01
    return bool(upright and resting and where["object_to_place_m"] < loop.settings.place_tolerance_m)
