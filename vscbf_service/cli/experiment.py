"""The ``vscbf experiment`` subcommands: ``paper`` (the grasp-and-place task) and ``campaign``.

:func:`register` adds the group to the ``vscbf`` parser's subparsers, :func:`register_bench`
adds ``sim`` to a ``vscbf bench`` group's subparsers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from vscbf_service.jsonable import jsonable
from vscbf_service.record.run_dir import write_run_metadata


def _cmd_paper(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from vscbf_service.record.run_record import load_run_record
    from vscbf_service.report.plots import plot_h_modes, series_from_record

    out = Path(args.out)
    if args.mode != "both":
        summary = _paper_run(args, args.mode, out)
        return 0 if _safe_and_done(summary) else 1
    summaries = {mode: _paper_run(args, mode, out / mode) for mode in ("exact", "off")}
    size = (summaries["exact"]["_size"], summaries["exact"]["_size_v"])
    series = {mode: series_from_record(load_run_record(out / mode, mode=mode), size) for mode in summaries}
    figure = plot_h_modes(series, out)
    both = {mode: {k: v for k, v in s.items() if not k.startswith("_")} for mode, s in summaries.items()}
    (out / "summary.json").write_text(json.dumps(jsonable({**both, "h_modes_plot": str(figure)}), indent=2))
    print(f"h_i(t) of both modes: {figure}", file=sys.stderr)
    return 0 if _safe_and_done(summaries["exact"]) else 1


def _safe_and_done(summary: dict[str, Any]) -> bool:
    return bool(
        summary["converged"] and summary["placed"] and float(summary["min_h"]) >= 0
        and float(summary["min_clearance_m"]) > 0
    )


def _paper_run(args: argparse.Namespace, mode: str, out: Path) -> dict[str, Any]:
    """One run of the paper task in ``mode``: summary.json, record and plots in ``out``; the summary."""
    import dataclasses

    from sim.closed_loop import ExperimentSettings
    from sim.experiment import preset_config, run_paper_task, with_mode
    from sim.scene import load_scene
    from vscbf_service.config import load_config
    from vscbf_service.record.run_record import load_run_record
    from vscbf_service.report.plots import plot_run, series_from_record

    cfg = load_config(args.config) if args.config else preset_config(args.gains)
    cfg = with_mode(cfg, mode)
    spec = load_scene(args.scene)
    settings = dataclasses.replace(ExperimentSettings(), servo_timeout_s=args.servo_timeout)
    out.mkdir(parents=True, exist_ok=True)
    write_run_metadata(
        out, cfg, command="experiment paper", gains=args.config or args.gains, scene=args.scene, mode=mode,
    )
    result = run_paper_task(cfg, spec, out_dir=out, settings=settings)
    summary = dict(result.summary)
    summary["gains"] = args.config or args.gains
    summary["scene"] = args.scene
    size = (spec.camera.width_px, spec.camera.height_px)
    record = load_run_record(out, mode=mode)
    files = plot_run(series_from_record(record, size), out)
    summary["plots"] = [str(f) for f in files]
    summary["record"] = str(result.record_path)
    (out / "summary.json").write_text(json.dumps(jsonable(summary), indent=2))
    print(json.dumps(jsonable(summary), indent=2))
    if summary["finding"]:
        print(f"finding ({mode}): {summary['finding']}", file=sys.stderr)
    summary["_size"], summary["_size_v"] = size
    return summary


def _cmd_campaign(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import dataclasses

    from sim.campaign import CampaignSettings, markdown_table, run_campaign

    settings = dataclasses.replace(CampaignSettings(), scale=args.scale)
    write_run_metadata(Path(args.out), settings, command="campaign", trials=args.trials, seed=args.seed,
                       gains=args.gains)
    table = run_campaign(
        args.trials, args.seed, out_dir=Path(args.out), jobs=args.jobs, settings=settings,
        preset=args.gains, progress=not args.quiet, executor=args.executor, scheduler=args.scheduler,
    )
    print(markdown_table(table))
    print(json.dumps(jsonable(table), indent=2))
    return 0


def _cmd_bench_sim(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from sim.bench import bench_closed_loop
    from vscbf_service.config import load_config

    cfg = load_config(args.config) if args.config else None
    print(json.dumps(jsonable(bench_closed_loop(cfg, args.seconds)), indent=2))
    return 0


def register_bench(bench_subparsers: Any) -> None:
    """Add ``sim`` (the rendered closed loop's realtime factor and per-frame costs) to ``vscbf bench``."""
    sim = bench_subparsers.add_parser(
        "sim", help="the rendered closed loop: realtime factor, per-frame render/perception/control [ms]"
    )
    sim.add_argument("--config", help="configuration file (default config/core.toml)")
    sim.add_argument("--seconds", type=float, default=10.0, help="simulated time [s]")
    sim.set_defaults(func=_cmd_bench_sim)


def register(subparsers: Any) -> None:
    """Add the ``experiment`` subcommand group (``paper``, ``campaign``) to an argparse subparsers object."""
    exp = subparsers.add_parser("experiment", help="the rendered MuJoCo experiments (issue 3)")
    sub = exp.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)

    paper = sub.add_parser(
        "paper", help="the paper's grasp-and-place task (y_d1 = [461, 460], then y_d2 = [359, 258])"
    )
    paper.add_argument("--out", default="runs/experiment-paper", help="output directory")
    paper.add_argument("--mode", choices=["exact", "paper", "off", "both"], default="exact",
                       help="safety filter; both: exact and off into OUT/exact and OUT/off, and their "
                       "h_i(t) on one figure (OUT/h_modes.png)")
    paper.add_argument(
        "--gains", choices=["tuned", "paper"], default="tuned",
        help="gain preset: the project's tuned defaults (config/core.toml) "
        "or the paper's (config/paper-gains.toml)",
    )
    paper.add_argument("--config", help="a configuration file (overrides --gains)")
    paper.add_argument("--scene", default="paper", help="scene name or TOML file")
    paper.add_argument("--servo-timeout", type=float, default=40.0, help="per servo phase [s] (simulated)")
    paper.set_defaults(func=_cmd_paper)

    camp = sub.add_parser("campaign", help="randomized trials for the arms exact, paper, off and IBVS")
    camp.add_argument("--trials", type=int, default=100)
    camp.add_argument("--seed", type=int, default=0)
    camp.add_argument("--out", default="runs/experiment-campaign", help="output directory")
    camp.add_argument("--jobs", type=int, default=None, help="worker processes (default: min(2, cores))")
    camp.add_argument("--scale", type=float, default=0.75, help="render resolution relative to 640x480")
    camp.add_argument("--gains", choices=["tuned", "paper"], default="tuned")
    camp.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    camp.add_argument("--executor", choices=["process", "dask"], default="process",
                      help="where the runs go: worker processes here (--jobs of them) or a "
                      "dask.distributed cluster (--scheduler; without one a LocalCluster of --jobs workers)")
    camp.add_argument("--scheduler", default=None,
                      help="the dask scheduler's address, e.g. tcp://HOST:8786 (with --executor dask)")
    camp.set_defaults(func=_cmd_campaign)

    bench = sub.add_parser("bench", help="benchmarks of the rendered loop (same as `vscbf bench sim`)")
    register_bench(bench.add_subparsers(dest="bench", metavar="BENCH", required=True))

