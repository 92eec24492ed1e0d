"""The ``vscbf`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from vscbf_service.errors import VscbfError
from vscbf_service.jsonable import jsonable


def _dump(obj: object) -> str:
    return json.dumps(jsonable(obj), indent=2)


def _cmd_demo_kinematic(args: argparse.Namespace) -> int:
    from sim.kinematic import default_scenario, run_kinematic
    from vscbf_service.config import load_config
    from vscbf_service.report.plots import plot_kinematic_run

    cfg = load_config(args.config)
    if args.sweep:
        from sim.kinematic import proof_cameras, proof_sweep

        result = proof_sweep(cfg, proof_cameras(args.sweep_seeds, args.sweep_corners))
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.json").write_text(_dump(result))
        print(_dump({k: v for k, v in result.items() if k != "rows"}))
        return 0
    modes = ["exact", "paper", "off"] if args.mode == "all" else [args.mode]
    scenario = default_scenario(cfg, seed=args.seed)
    out = Path(args.out)
    summaries = {}
    for mode in modes:
        run = run_kinematic(cfg, scenario, mode=mode, max_time_s=args.max_time)
        summary = run.summary()
        summary["seed"] = args.seed
        summaries[mode] = summary
        files = plot_kinematic_run(run, out / mode)
        (out / mode / "summary.json").write_text(_dump(summary))
        print(f"[{mode}] min h {summary['min_h']:.4f} m, final error "
              f"{summary['final_pixel_error_px']:.3f} px, time to goal {summary['time_to_goal_s']:.2f} s, "
              f"theta error {summary['theta_rel_err_final']:.2e}; plots: "
              + ", ".join(str(f) for f in files))
    (out / "summary.json").write_text(_dump(summaries))
    print(_dump(summaries))
    return 0


def _cmd_bench_service(args: argparse.Namespace) -> int:
    from vscbf_service.bench.service import DEFAULT_RATES_HZ, bench_service
    from vscbf_service.config import load_config

    cfg = load_config(args.config) if args.config else None
    rates = tuple(args.rates) if args.rates else DEFAULT_RATES_HZ
    print(_dump(bench_service(cfg, rate_hz=args.rate, seconds=args.seconds, rates_hz=rates,
                              latency_seconds=args.latency_seconds,
                              compare_marker_search=args.compare_marker_search)))
    return 0


def _cmd_bench_control(args: argparse.Namespace) -> int:
    from vscbf_service.bench.control import bench_control
    from vscbf_service.config import load_config

    print(_dump(bench_control(load_config(args.config), cycles=args.cycles, seed=args.seed)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="vscbf",
        description="Adaptive visual-servoing CBF for a UR3 with an uncalibrated eye-in-hand RGB-D camera.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    demo = sub.add_parser("demo", help="closed-loop demonstrations")
    demo_sub = demo.add_subparsers(dest="demo", metavar="DEMO", required=True)
    kin = demo_sub.add_parser(
        "kinematic",
        help="the control core in closed loop through the true projection (no rendering)",
    )
    kin.add_argument("--config", help="configuration file (default config/core.toml)")
    kin.add_argument("--mode", choices=["exact", "paper", "off", "all"], default="all")
    kin.add_argument("--seed", type=int, default=0, help="seed of the miscalibrated true camera")
    kin.add_argument("--max-time", type=float, default=25.0, help="simulated time limit [s]")
    kin.add_argument("--out", default="runs/demo-kinematic", help="output directory")
    kin.add_argument("--sweep", action="store_true",
                     help="run the proof over many cameras of the box and print the aggregate")
    kin.add_argument("--sweep-seeds", type=int, default=24, help="random cameras in the sweep")
    kin.add_argument("--sweep-corners", type=int, default=32, help="box corners in the sweep")
    kin.set_defaults(func=_cmd_demo_kinematic)

    bench = sub.add_parser("bench", help="benchmarks (print one JSON object)")
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH", required=True)
    ctl = bench_sub.add_parser("control", help="full control cycles on closed-loop trajectories")
    ctl.add_argument("--config", help="configuration file (default config/core.toml)")
    ctl.add_argument("--cycles", type=int, default=10_000)
    ctl.add_argument("--seed", type=int, default=0)
    ctl.set_defaults(func=_cmd_bench_control)
    svc = bench_sub.add_parser(
        "service", help="the service loop: frame-to-speedj latency and the highest camera rate without drops"
    )
    svc.add_argument("--config", help="configuration file (default config/sim.toml)")
    svc.add_argument("--rate", type=float, default=30.0, help="camera rate of the latency figures [Hz]")
    svc.add_argument("--seconds", type=float, default=6.0, help="run time per rate of the sweep [s]")
    svc.add_argument("--latency-seconds", type=float, default=20.0,
                     help="run time at --rate, where the latency is measured [s]")
    svc.add_argument("--compare-marker-search", action="store_true",
                     help="measure the latency again with the other service.marker_search")
    svc.add_argument("--rates", type=float, nargs="+", default=None,
                     help="camera rates to try for max_rate_hz [Hz] (default 30 60 90 120 150 200 250)")
    svc.set_defaults(func=_cmd_bench_service)
    # the modules that add subcommands of their own, each with register(subparsers)
    from sim.mock_robot import cli as mock_robot_cli
    from vscbf_service.cli import calibrate, experiment, recordings, report
    from vscbf_service.dashboard import cli as dashboard_cli
    from vscbf_service.runtime import run_cli

    experiment.register_bench(bench_sub)
    for module in (run_cli, experiment, calibrate, mock_robot_cli, recordings, report, dashboard_cli):
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``vscbf`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except VscbfError as error:
        print(f"vscbf: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
