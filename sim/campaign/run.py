"""Running a campaign: every trial's arms in a process pool, each an excitation and the place servo."""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim.campaign.ibvs import ibvs_command
from sim.campaign.sensor import FrameDistorter, pixel_noise, render_focal_px
from sim.campaign.settings import ARMS, SWEEP, CampaignSettings, scaled_config
from sim.campaign.summary import mark_blocked, markdown_table, summarize
from sim.campaign.trials import Trial, _scaled_camera, _trial_rng, campaign_config, make_trial, trial_scene
from sim.scene import load_scene
from vscbf_service.config import VscbfConfig
from vscbf_service.control.core import PointMeasurement
from vscbf_service.errors import VscbfError
from vscbf_service.jsonable import jsonable

# --------------------------------------------------------------------------- running


def _worker_init() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")


@dataclass(frozen=True)
class TrialJob:
    """One run: a trial, an arm, the settings, the configuration (full resolution), where to record.

    The configuration travels with the job (loaded once by the caller), so that a worker
    never re-reads a file that may change while a campaign runs.
    """

    trial: Trial
    arm: str
    settings: CampaignSettings
    config: VscbfConfig
    record_dir: Path | None = None


class _SweptClearance:
    """The least true clearance to each obstacle over every physics step [m]."""

    def __init__(self, monitor: Any, n_obstacles: int):
        self.monitor = monitor
        self.min_m = [math.inf] * n_obstacles

    def __call__(self, data: Any) -> None:
        per = self.monitor(data).per_obstacle_m
        self.min_m = [min(a, b) for a, b in zip(self.min_m, per, strict=True)]


def run_trial_arm(job: TrialJob) -> dict[str, Any]:
    """Run one trial for one arm (or the :data:`SWEEP`); returns its JSON-ready result.

    The sweep runs the ``off`` arm with the obstacles' collisions disabled (nothing
    deflects it; the camera still sees them, and ``off`` ignores them) and measures the
    true clearance of the robot's end to each obstacle after every physics step: an
    obstacle *blocks the way* when the unfiltered arm's swept gripper, camera and flange
    reach it (clearance ≤ 0). Ground-truth geometry, not any arm's contacts.
    """
    from sim.closed_loop import ClosedLoop, ExperimentSettings, ServoResult
    from sim.experiment import with_mode
    from vscbf_service.record.run_record import RECORD_FILE

    trial, arm, s = job.trial, job.arm, job.settings
    full = campaign_config(job.config, s)
    cfg = scaled_config(with_mode(full, "off" if arm in ("ibvs", SWEEP) else arm), s.scale)
    camera = _scaled_camera(trial.camera, s.scale)
    size = (cfg.camera.width_px, cfg.camera.height_px)
    f_r = render_focal_px(camera, size)
    spec = trial_scene(load_scene("paper"), trial, s.scale, f_r, s)
    rng = _trial_rng(trial.seed, 10_000 + trial.index)  # the same noise for every arm
    distort = FrameDistorter(camera, size[0], size[1], f_r, s, rng)
    settings = ExperimentSettings(
        goal_px=s.goal_px * s.scale, hold_s=s.hold_s, servo_timeout_s=s.servo_timeout_s,
    )
    y_d = np.array(settings.y_d2_px) * s.scale
    record = (
        None if job.record_dir is None else job.record_dir / f"trial{trial.index:03d}-{arm}" / RECORD_FILE
    )
    loop = ClosedLoop(cfg, spec, settings=settings, frame_filter=distort, record_path=record,
                      noise=pixel_noise(s.pixel_noise_px * s.scale, size, rng), camera=camera)
    swept: _SweptClearance | None = None
    if arm == SWEEP:
        # after the monitors took their geoms: no contact with an obstacle from now on
        model = loop.model
        bodies = {model.body(o.name).id for o in spec.obstacles}
        for g in range(model.ngeom):
            if model.geom_bodyid[g] in bodies:
                model.geom_contype[g] = model.geom_conaffinity[g] = 0
        swept = _SweptClearance(loop.clearance, len(spec.obstacles))
        loop.on_step = swept
    controller = None
    if arm == "ibvs":
        limits = np.array(cfg.robot.operating_speed_limits_rad_s)

        def controller(lp: Any, _result: Any, target: PointMeasurement | None) -> np.ndarray:
            return ibvs_command(camera, lp.kin, lp.q, target, y_d, s.ibvs_gain_per_s, limits)

    wall0 = time.perf_counter()
    try:
        try:
            loop.calibrate_end_effector()  # y_ξ from the gripper's fiducial, the arm held
        except VscbfError as error:  # a failed run, not a failed campaign
            servo = ServoResult(False, math.inf, math.nan, f"y_xi not measured: {error}")
        else:
            loop.track("place")
            loop.excite()
            servo = loop.servo("servo_place", y_d, controller=controller)
    finally:
        loop.close()
    st = loop.stats
    events = loop.contacts.events
    extra: dict[str, Any] = {}
    if swept is not None:
        extra = {
            "swept_clearance_m": dict(zip((o.name for o in spec.obstacles), swept.min_m, strict=True)),
            "blocked_by": [o.name for o, c in zip(spec.obstacles, swept.min_m, strict=True) if c <= 0.0],
        }
    return {
        "trial": trial.index, "arm": arm, "blocking": trial.blocking,
        "blocker_placed": trial.blocking,
        **extra,
        "contacts": [dataclasses.asdict(e) for e in events],
        # collisions with an obstacle that had an h_i in the cycle before: inside the
        # paper's assumptions (in the image, beyond the blind range); without: outside them
        "collisions_with_h": sum(e.h is not None for e in events),
        "collisions_without_h": sum(e.h is None for e in events),
        "converged": servo.converged,
        "final_pixel_error_px": servo.final_error_px / s.scale,
        "time_to_goal_s": servo.time_to_goal_s,
        "collisions": loop.contacts.episodes,
        "min_h": st.min_h, "min_clearance_m": st.min_clearance_m,
        "unprotected_contact_cycles": st.unprotected_cycles,
        "failed_cycles": st.failed_cycles, "failure": servo.reason,
        "sim_time_s": loop.sim.time_s, "wall_time_s": time.perf_counter() - wall0,
    }


def _progress(done: int, total: int, t0: float, failures: int = 0) -> None:
    """One line on stderr: runs done, failures (runs that did not reach the goal), ETA."""
    width = 30
    frac = done / total if total else 1.0
    elapsed = time.perf_counter() - t0
    eta = elapsed / done * (total - done) if done else math.nan
    bar = "#" * round(width * frac) + "." * (width - round(width * frac))
    sys.stderr.write(f"\r[{bar}] {done}/{total} runs, {failures} failed, {elapsed:.0f} s elapsed, "
                     f"eta {eta:.0f} s ")
    sys.stderr.flush()
    if done == total:
        sys.stderr.write("\n")


#: where the runs go: worker processes on this machine, or a dask.distributed cluster
EXECUTORS = ("process", "dask")


def _run_dask(work: list[TrialJob], scheduler: str | None, jobs: int) -> Iterator[dict[str, Any]]:
    """Run the jobs on a dask.distributed cluster; yield the results as they finish.

    ``scheduler``: the cluster's address; None: a LocalCluster of ``jobs`` single-threaded
    worker processes on 127.0.0.1.
    """
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as error:  # an optional dependency
        raise VscbfError("the dask executor needs dask.distributed (pip install 'vscbf[cluster]')") from error
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        client.run(_worker_init)
        # pure=False: every job runs (no result cache keyed on its arguments); one task each
        futures = client.map(run_trial_arm, work, pure=False)
        for future in as_completed(futures):
            yield future.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_campaign(
    trials: int, seed: int, *, out_dir: Path | None = None, jobs: int | None = None,
    settings: CampaignSettings | None = None, preset: str = "tuned", arms: Sequence[str] = ARMS,
    progress: bool = True, executor: str = "process", scheduler: str | None = None,
) -> dict[str, Any]:
    """Run ``trials`` trials of every arm; returns the table.

    ``executor``: ``process`` (``jobs`` worker processes here) or ``dask`` (a
    dask.distributed cluster at ``scheduler``, e.g. ``tcp://HOST:8786``; without one a
    LocalCluster of ``jobs`` workers on 127.0.0.1). Every run is deterministic in its
    trial and arm, so the results do not depend on the executor or the order of completion.
    """
    from sim.experiment import preset_config

    if executor not in EXECUTORS:
        raise VscbfError(f"unknown executor {executor!r} (known: {', '.join(EXECUTORS)})")
    if scheduler is not None and executor != "dask":
        raise VscbfError("--scheduler needs --executor dask")
    s = settings or CampaignSettings()
    cfg = preset_config(preset)
    base = load_scene("paper")
    trial_list = [make_trial(cfg, base, i, seed, s) for i in range(trials)]
    work = [TrialJob(t, arm, s, cfg) for t in trial_list for arm in (*arms, SWEEP)]
    jobs = jobs or min(2, os.cpu_count() or 1)
    results: list[dict[str, Any]] = []
    failures = 0
    t0 = time.perf_counter()
    if progress:
        _progress(0, len(work), t0)
    stream: Iterable[dict[str, Any]]
    pool = None
    if executor == "dask":
        stream = _run_dask(work, scheduler, jobs)
    elif jobs <= 1:
        stream = (run_trial_arm(job) for job in work)
    else:
        pool = multiprocessing.get_context("spawn").Pool(jobs, initializer=_worker_init)
        stream = pool.imap_unordered(run_trial_arm, work)
    try:
        for result in stream:
            results.append(result)
            failures += bool(result.get("failure")) or bool(result.get("collisions"))
            if progress:
                _progress(len(results), len(work), t0, failures)
    except BaseException:
        if pool is not None:
            pool.terminate()
        raise
    if pool is not None:
        pool.close()
        pool.join()
    order = [*arms, SWEEP]
    results.sort(key=lambda r: (r["trial"], order.index(r["arm"])))
    results = mark_blocked(results)
    table = summarize(results, arms, s, trials, seed)
    table["wall_time_s"] = time.perf_counter() - t0
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "trials.json").write_text(json.dumps(jsonable(results), indent=1))
        (out_dir / "table.json").write_text(json.dumps(jsonable(table), indent=2))
        (out_dir / "table.md").write_text(markdown_table(table))
    return table
