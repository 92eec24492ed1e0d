"""PNG plots of a closed-loop run (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_kinematic_run(run: object, out_dir: Path) -> list[Path]:
    """h_i(t) (the paper's Fig. 2), ‖Δy‖(t), θ̂ error and joint speeds; returns the files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(run.t_s)  # type: ignore[attr-defined]
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []

    fig, ax = plt.subplots(figsize=(7, 4))
    h = np.array(run.h) if run.h and len(run.names) else np.zeros((len(t), 0))  # type: ignore[attr-defined]
    for i, name in enumerate(run.names):  # type: ignore[attr-defined]
        ax.plot(t, h[:, i], label=name)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set(xlabel="t [s]", ylabel="h_i [m]", title=f"VS-CBF h_i(t), mode {run.mode}")  # type: ignore[attr-defined]
    if len(run.names):  # type: ignore[attr-defined]
        ax.legend()
    files.append(_save(fig, out_dir / "h.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.semilogy(t, np.maximum(run.dy_norm_px, 1e-6))  # type: ignore[attr-defined]
    ax.set(xlabel="t [s]", ylabel="‖Δy‖ [px]", title="image error")
    files.append(_save(fig, out_dir / "pixel_error.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.semilogy(t, np.maximum(run.theta_rel_err, 1e-9))  # type: ignore[attr-defined]
    ax.set(xlabel="t [s]", ylabel="‖θ̂ − θ‖ / ‖θ‖", title="target estimator error")
    files.append(_save(fig, out_dir / "theta_error.png"))

    fig, axes = plt.subplots(6, 1, figsize=(7, 9), sharex=True)
    u_nom, u = np.array(run.u_nom), np.array(run.u)  # type: ignore[attr-defined]
    for j, a in enumerate(axes):
        a.plot(t, u_nom[:, j], "--", lw=0.9, label="û (nominal)")
        a.plot(t, u[:, j], lw=0.9, label="u (filtered)")
        a.set_ylabel(f"q̇{j + 1}")
    axes[0].legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("joint speeds [rad/s]")
    files.append(_save(fig, out_dir / "joint_speeds.png"))

    fig, ax = plt.subplots(figsize=(6, 4.5))
    y = np.array(run.y_px)  # type: ignore[attr-defined]
    ax.plot(y[:, 0], y[:, 1], lw=1)
    ax.set(xlim=(0, 640), ylim=(480, 0), xlabel="u [px]", ylabel="v [px]", title="target in the image")
    files.append(_save(fig, out_dir / "image_trajectory.png"))
    return files


def _save(fig: object, path: Path) -> Path:
    fig.tight_layout()  # type: ignore[attr-defined]
    fig.savefig(path, dpi=110)  # type: ignore[attr-defined]
    import matplotlib.pyplot as plt

    plt.close(fig)  # type: ignore[arg-type]
    return path
