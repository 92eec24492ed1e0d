"""PNG plots of a closed-loop run (matplotlib, headless).

:func:`plot_run` draws a :class:`RunSeries`, the arrays that every run gives: the
kinematic demo's :class:`~sim.kinematic.KinematicRun` (:func:`series_from_kinematic`)
and the rendered experiment's run record (:func:`series_from_record`, from
``vscbf_service.record.run_record.RunRecord``), so both give the same plots.
:func:`plot_campaign` draws a campaign's per-arm distributions (:class:`CampaignSeries`)
and :func:`plot_campaign_h` the h(t) of a campaign's recorded runs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class RunSeries:
    """Per-cycle arrays of a run (NaN where a value is missing).

    ``t_s`` (N,) [s]; ``h`` (N, n) [m] per obstacle in ``names``; ``dy_norm_px`` (N,)
    [px]; ``theta_rel_err`` (N,); ``u_nom``, ``u`` (N, 6) [rad/s]; ``y_px`` (N, 2) [px];
    ``phase`` (N,); ``clearance_m`` (N,) [m] or None (the true clearance, simulation only).
    """

    mode: str
    names: tuple[str, ...]
    t_s: np.ndarray
    h: np.ndarray
    dy_norm_px: np.ndarray
    theta_rel_err: np.ndarray
    u_nom: np.ndarray
    u: np.ndarray
    y_px: np.ndarray
    phase: tuple[str, ...]
    image_size_px: tuple[int, int] = (640, 480)
    clearance_m: np.ndarray | None = None


def series_from_kinematic(run: Any) -> RunSeries:
    """The series of a :class:`sim.kinematic.KinematicRun`."""
    n = len(run.t_s)
    return RunSeries(
        mode=run.mode,
        names=tuple(run.names),
        t_s=np.asarray(run.t_s, dtype=float),
        h=np.array(run.h, dtype=float).reshape(n, len(run.names)),
        dy_norm_px=np.asarray(run.dy_norm_px, dtype=float),
        theta_rel_err=np.asarray(run.theta_rel_err, dtype=float),
        u_nom=np.array(run.u_nom, dtype=float).reshape(n, -1),
        u=np.array(run.u, dtype=float).reshape(n, -1),
        y_px=np.array(run.y_px, dtype=float).reshape(n, 2),
        phase=tuple(run.phase),
    )


def series_from_record(record: Any, image_size_px: tuple[int, int] = (640, 480)) -> RunSeries:
    """The series of a loaded run record (``vscbf_service.record.run_record.RunRecord``)."""
    return RunSeries(
        mode=record.mode,
        names=tuple(record.names),
        t_s=np.asarray(record.t_s, dtype=float),
        h=np.asarray(record.h, dtype=float),
        dy_norm_px=np.asarray(record.dy_norm_px, dtype=float),
        theta_rel_err=np.asarray(record.theta_rel_err, dtype=float),
        u_nom=np.asarray(record.u_nom, dtype=float),
        u=np.asarray(record.u, dtype=float),
        y_px=np.asarray(record.y_px, dtype=float),
        phase=tuple(record.phase),
        image_size_px=image_size_px,
        clearance_m=np.asarray(record.clearance_m, dtype=float),
    )


def plot_kinematic_run(run: object, out_dir: Path) -> list[Path]:
    """h_i(t) (the paper's Fig. 2), ‖Δy‖(t), θ̂ error and joint speeds; returns the files."""
    return plot_run(series_from_kinematic(run), out_dir)


def plot_run(s: RunSeries, out_dir: Path) -> list[Path]:
    """Write the run's PNG plots into ``out_dir``; returns the files.

    ``h.png`` (h_i(t) as in the paper's Fig. 2), ``pixel_error.png`` (‖Δy‖(t)),
    ``theta_error.png`` (θ̂ against the truth), ``joint_speeds.png`` (nominal against
    filtered), ``image_trajectory.png`` (the tracked point per phase) and, with a true
    clearance, ``clearance.png``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = s.t_s
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []

    fig, ax = plt.subplots(figsize=(7, 4))
    for i, name in enumerate(s.names):
        ax.plot(t, s.h[:, i], label=name)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set(xlabel="t [s]", ylabel="h_i [m]", title=f"VS-CBF h_i(t), mode {s.mode}")
    if s.names:
        ax.legend()
    files.append(_save(fig, out_dir / "h.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    with np.errstate(invalid="ignore"):
        ax.semilogy(t, np.maximum(s.dy_norm_px, 1e-6))
    ax.set(xlabel="t [s]", ylabel="‖Δy‖ [px]", title="image error")
    files.append(_save(fig, out_dir / "pixel_error.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    with np.errstate(invalid="ignore"):
        ax.semilogy(t, np.maximum(s.theta_rel_err, 1e-9))
    ax.set(xlabel="t [s]", ylabel="‖θ̂ − θ‖ / ‖θ‖", title="target estimator error")
    files.append(_save(fig, out_dir / "theta_error.png"))

    fig, axes = plt.subplots(6, 1, figsize=(7, 9), sharex=True)
    for j, a in enumerate(axes):
        a.plot(t, s.u_nom[:, j], "--", lw=0.9, label="û (nominal)")
        a.plot(t, s.u[:, j], lw=0.9, label="u (filtered)")
        a.set_ylabel(f"q̇{j + 1}")
    axes[0].legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("joint speeds [rad/s]")
    files.append(_save(fig, out_dir / "joint_speeds.png"))

    fig, ax = plt.subplots(figsize=(6, 4.5))
    phases = list(dict.fromkeys(s.phase))
    for phase in phases:
        mask = np.array([p == phase for p in s.phase])
        y = np.where(mask[:, None], s.y_px, np.nan)
        if np.isfinite(y).any():
            ax.plot(y[:, 0], y[:, 1], lw=1, label=phase)
    w, h = s.image_size_px
    ax.set(xlim=(0, w), ylim=(h, 0), xlabel="u [px]", ylabel="v [px]", title="tracked point in the image")
    if len(phases) > 1:
        ax.legend(fontsize=7)
    files.append(_save(fig, out_dir / "image_trajectory.png"))

    if s.clearance_m is not None:
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.plot(t, s.clearance_m, label="true clearance")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set(xlabel="t [s]", ylabel="[m]", title="true clearance (gripper, camera, flange to obstacles)")
        files.append(_save(fig, out_dir / "clearance.png"))
    return files


@dataclass(frozen=True)
class CampaignSeries:
    """Per-trial values of a campaign, per arm (``inf`` and NaN kept: they are counted, not drawn).

    ``arms`` in table order; ``blocking`` arm → (n,) bool, whether each of the arm's trials
    had a blocker on the unfiltered path; ``metrics`` metric name (a key of
    :data:`CAMPAIGN_METRICS`) → arm → (n,) values in the metric's unit.
    """

    arms: tuple[str, ...]
    blocking: Mapping[str, np.ndarray]
    metrics: Mapping[str, Mapping[str, np.ndarray]]


#: campaign metric → (file, axis label, title, whether 0 is the safety boundary)
CAMPAIGN_METRICS: dict[str, tuple[str, str, str, bool]] = {
    "min_h": ("campaign_min_h.png", "min h over the run [m]", "lowest h_i per run", True),
    "min_clearance_m": (
        "campaign_min_clearance.png", "min true clearance [m]", "lowest true clearance per run", True
    ),
    "time_to_goal_s": ("campaign_time_to_goal.png", "time to goal [s]", "time to goal per run", False),
    "final_pixel_error_px": (
        "campaign_final_pixel_error.png", "final ‖Δy‖ [px]", "final image error per run", False
    ),
}


def plot_campaign(s: CampaignSeries, out_dir: Path) -> list[Path]:
    """Write one strip-and-box plot per metric of :data:`CAMPAIGN_METRICS` in ``s``; returns the files.

    Each arm's runs are dots (crosses for trials with a blocker) over a box of their finite
    values; below the arm's name, how many runs had no finite value (``∞``: min h of a run
    that never saw an obstacle; ``n/a``: no time to goal, the run did not converge).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    rng = np.random.default_rng(0)  # the strips' horizontal jitter, the same on every report
    for metric, (file, ylabel, title, boundary) in CAMPAIGN_METRICS.items():
        if metric not in s.metrics:
            continue
        per_arm = s.metrics[metric]
        fig, ax = plt.subplots(figsize=(7, 4))
        labels = []
        for i, arm in enumerate(s.arms):
            v = np.asarray(per_arm.get(arm, np.empty(0)), dtype=float)
            blocked = np.asarray(s.blocking.get(arm, np.zeros(len(v), dtype=bool)), dtype=bool)
            finite = np.isfinite(v)
            if finite.any():
                ax.boxplot([v[finite]], positions=[i], widths=0.5, showfliers=False,
                           medianprops={"color": "k"})
            x = i + rng.uniform(-0.15, 0.15, len(v))
            free = finite & ~blocked
            hit = finite & blocked
            ax.plot(x[free], v[free], "o", ms=4, color="tab:blue", alpha=0.7,
                    label="no blocker" if i == 0 else None)
            ax.plot(x[hit], v[hit], "x", ms=6, color="tab:red",
                    label="blocker on the unfiltered path" if i == 0 else None)
            label = f"{arm}\n(n={len(v)})"
            n_inf = int(np.sum(np.isinf(v)))
            n_nan = int(np.sum(np.isnan(v)))
            if n_inf:
                label += f"\n{n_inf} ∞"
            if n_nan:
                label += f"\n{n_nan} n/a"
            labels.append(label)
        ax.set_xticks(range(len(s.arms)), labels)
        ax.set_xlim(-0.6, len(s.arms) - 0.4)
        if boundary:
            ax.axhline(0.0, color="k", lw=0.8)
        ax.set(ylabel=ylabel, title=title)
        ax.legend(fontsize=7, loc="best")
        files.append(_save(fig, out_dir / file))
    return files


def plot_campaign_h(runs: Mapping[str, Sequence[RunSeries]], out_dir: Path) -> Path:
    """Write ``campaign_h.png``: min_i h_i(t) of every recorded run, one panel per arm; returns it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    arms = list(runs)
    fig, axes = plt.subplots(len(arms), 1, figsize=(7, 2.2 + 1.6 * len(arms)), sharex=True, squeeze=False)
    for ax, arm in zip(axes[:, 0], arms, strict=True):
        for series in runs[arm]:
            h = np.asarray(series.h, dtype=float).reshape(len(series.t_s), -1)
            seen = np.isfinite(h).any(axis=1)
            lowest = np.full(len(series.t_s), np.nan)
            lowest[seen] = np.nanmin(h[seen], axis=1)
            ax.plot(series.t_s, lowest, lw=0.8)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_ylabel(f"{arm}\nmin h_i [m]")
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle("lowest h_i(t) of every recorded run")
    return _save(fig, out_dir / "campaign_h.png")


def plot_h_modes(runs: Mapping[str, RunSeries], out_dir: Path) -> Path:
    """Write ``h_modes.png``: h_i(t) of the same task under each filter mode, on one figure.

    One colour per mode, one line style per obstacle; h = 0 and the contacts' side marked.
    Returns the file.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 4))
    styles = ("-", "--", ":", "-.")
    for k, (mode, series) in enumerate(runs.items()):
        colour = f"C{k}"
        for i, name in enumerate(series.names):
            h = np.asarray(series.h, dtype=float).reshape(len(series.t_s), -1)[:, i]
            if np.isfinite(h).any():
                ax.plot(series.t_s, h, styles[i % len(styles)], color=colour, lw=1.0, label=f"{mode}: {name}")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("h_i [m]")
    ax.set_title("h_i(t) by filter mode (below 0: the paper's safe set is left)")
    ax.legend(fontsize=7, ncol=2)
    return _save(fig, out_dir / "h_modes.png")


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
