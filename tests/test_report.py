"""vscbf report: HTML reports of synthetic runs and campaigns, their errors, the CLI."""

from __future__ import annotations

import base64
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.campaign import ARMS, CampaignSettings, summarize
from vscbf_service.cli import main
from vscbf_service.errors import VscbfError
from vscbf_service.jsonable import jsonable
from vscbf_service.record.run_dir import write_run_metadata
from vscbf_service.record.run_record import CycleRecord, RunRecorder
from vscbf_service.report import ReportError, detect_kind, write_report
from vscbf_service.report.html import NO_TRUTH, REPORT_FILE, format_value, plots_dir_for

RUN_PLOTS = {"h.png", "pixel_error.png", "theta_error.png", "joint_speeds.png",
             "image_trajectory.png", "clearance.png"}
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _cycles(n: int, truth: bool) -> list[CycleRecord]:
    out = []
    for k in range(n):
        t = 0.05 * k
        phase = "excite" if k < n // 3 else "servo_grasp"
        dy = None if phase == "excite" else [40.0 * math.exp(-t), -30.0 * math.exp(-t)]
        y = [300.0 + (dy[0] if dy else 10.0), 250.0 + (dy[1] if dy else 5.0)]
        h = {"obstacle_a": 0.2 - 0.002 * k}
        if k % 2:
            h["obstacle_b"] = 0.5 - 0.001 * k
        u_nom = [0.1 * math.sin(t + j) for j in range(6)]
        out.append(CycleRecord(
            t_s=t, phase=phase, q_rad=[0.01 * k] * 6, y_px=y, y_d_px=None if dy is None else [300.0, 250.0],
            dy_px=dy, h_m=h, u_nom_rad_s=u_nom, u_rad_s=[0.8 * v for v in u_nom],
            theta_rel_err=0.3 * math.exp(-t) if truth else None,
            clearance_m=0.1 - 0.001 * k if truth else math.nan,
            clearance_per_obstacle_m={"obstacle_a": 0.1 - 0.001 * k} if truth else {},
            ok=k != 5, reason="" if k != 5 else "solver: infeasible", solver_status="solved", slack=0.0,
            target_outcome="ok",
        ))
    return out


def _write_record(run_dir: Path, n: int = 40, truth: bool = True) -> None:
    with RunRecorder(run_dir / "record.jsonl") as rec:
        for c in _cycles(n, truth):
            rec.write(c)


SUMMARY = {
    "mode": "exact", "min_h": 0.0123456, "min_clearance_m": 0.00712, "final_pixel_error_px": 0.2278,
    "converged": True, "collisions": 0, "cycles": 40, "failure_reasons": {"solver: infeasible": 1},
    "failure": "", "per_frame_median_ms": {"render": 6.94, "control": 0.43},
    "finding": "h >= 0 held, yet <b>the clearance</b> reached zero & more",
}


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    d = tmp_path / "run"
    _write_record(d)
    (d / "summary.json").write_text(json.dumps(SUMMARY))
    write_run_metadata(d, {"filter": {"mode": "exact"}, "camera": {"width_px": 640, "height_px": 480}},
                       command="experiment paper", mode="exact")
    events = [
        {"t_s": 0.5, "kind": "phase", "message": "servo_grasp started", "level": "info", "data": None,
         "cause": "excitation done"},
        {"t_s": 1.25, "kind": "filter", "message": "QP <infeasible> & slack", "level": "warning",
         "data": {"slack": 0.01}},
    ]
    (d / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    return d


def _trial_row(trial: int, arm: str, blocking: bool, collisions: int, min_h: float, clearance: float,
               converged: bool, time_to_goal: float) -> dict[str, object]:
    return {
        "trial": trial, "arm": arm, "blocking": blocking, "converged": converged,
        "final_pixel_error_px": 0.4 + 0.1 * trial, "time_to_goal_s": time_to_goal, "collisions": collisions,
        "min_h": min_h, "min_clearance_m": clearance, "unprotected_contact_cycles": 3 * collisions,
        "failed_cycles": 0, "failure": "" if converged else "timeout", "sim_time_s": 8.0, "wall_time_s": 3.0,
    }


@pytest.fixture
def campaign_dir(tmp_path: Path) -> tuple[Path, dict[str, object]]:
    d = tmp_path / "campaign"
    d.mkdir()
    rows = []
    for arm in ARMS:
        rows.append(_trial_row(0, arm, False, 0, math.inf, 0.22, True, 2.0))
        # trial 1: a blocker; every arm touches it while h stays >= 0 (the blind-zone finding)
        rows.append(_trial_row(1, arm, True, 1, 0.31, -0.004, False, math.nan))
        rows.append(_trial_row(2, arm, False, 0, 0.05 if arm != "off" else -0.01, 0.15, True, 3.5))
    settings = CampaignSettings()
    table = summarize(rows, ARMS, settings, trials=3, seed=7)
    (d / "trials.json").write_text(json.dumps(jsonable(rows), indent=1))
    (d / "table.json").write_text(json.dumps(jsonable(table), indent=2))
    write_run_metadata(d, settings, command="campaign", trials=3, seed=7)
    for arm in ("exact", "off"):
        _write_record(d / f"trial001-{arm}", n=20)
    return d, table


def _images(page: str) -> list[bytes]:
    return [base64.b64decode(m) for m in re.findall(r'<img [^>]*src="data:image/png;base64,([^"]+)"', page)]


def _assert_self_contained(page: str) -> None:
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", page, re.IGNORECASE)
    assert "<script" not in page.lower() and "<link" not in page.lower()
    srcs = re.findall(r'src="([^"]*)"', page)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    for png in _images(page):
        assert png.startswith(PNG_SIGNATURE)


# --------------------------------------------------------------------------- runs


def test_run_report(run_dir: Path) -> None:
    report = write_report(run_dir)
    assert report.kind == "run" and report.path == run_dir / REPORT_FILE
    assert {f.name for f in report.figures} == RUN_PLOTS
    assert all(f.parent == plots_dir_for(report.path) and f.is_file() for f in report.figures)
    page = report.path.read_text()
    _assert_self_contained(page)
    assert len(_images(page)) == len(RUN_PLOTS)
    # the summary's values, as formatted
    for key in ("min_h", "min_clearance_m", "final_pixel_error_px"):
        assert f"<th>{key}</th><td class=\"num\">{format_value(SUMMARY[key])}</td>" in page
    assert "0.0123456" in page and "per_frame_median_ms.render" in page
    # the finding, escaped
    assert "&lt;b&gt;the clearance&lt;/b&gt; reached zero &amp; more" in page and "<b>the" not in page
    # statistics from the record itself: 40 cycles, the lowest h of obstacle_a at the last cycle
    assert "<th>cycles</th><td class=\"num\">40</td>" in page
    assert format_value(0.2 - 0.002 * 39) in page
    # events, escaped, warning highlighted
    assert "QP &lt;infeasible&gt; &amp; slack" in page and '<tr class="warning">' in page
    assert "servo_grasp started" in page and "excitation done" in page
    assert "<details><summary>config.json" in page and "experiment paper" in page
    assert "git_commit" in page and "numpy" in page


def test_run_report_without_ground_truth(tmp_path: Path) -> None:
    d = tmp_path / "robot-run"
    _write_record(d, truth=False)
    out = tmp_path / "elsewhere" / "robot.html"
    report = write_report(d, out)
    assert report.path == out and out.is_file()
    names = {f.name for f in report.figures}
    assert names == RUN_PLOTS - {"theta_error.png", "clearance.png"}
    assert sorted(p.name for p in plots_dir_for(out).iterdir()) == sorted(names)
    page = out.read_text()
    _assert_self_contained(page)
    assert page.count(NO_TRUTH) >= 2
    assert "summary.json absent" in page and "config.json absent" in page and "versions.json absent" in page
    assert "Events" not in page  # no events.jsonl: no events section
    assert not (d / REPORT_FILE).exists()


def test_cut_short_last_line_is_reported(run_dir: Path) -> None:
    with open(run_dir / "record.jsonl", "a") as fh:
        fh.write('{"t_s": 9.9, "pha')
    page = write_report(run_dir).path.read_text()
    assert "<th>cycles</th><td class=\"num\">40</td>" in page


# --------------------------------------------------------------------------- campaigns


def test_campaign_report(campaign_dir: tuple[Path, dict[str, object]]) -> None:
    d, table = campaign_dir
    assert detect_kind(d) == "campaign"
    report = write_report(d)
    assert report.kind == "campaign"
    names = {f.name for f in report.figures}
    assert names == {"campaign_min_h.png", "campaign_min_clearance.png", "campaign_time_to_goal.png",
                     "campaign_final_pixel_error.png", "campaign_h.png"}
    page = report.path.read_text()
    _assert_self_contained(page)
    assert len(_images(page)) == len(names)
    arms = table["arms"]
    assert isinstance(arms, dict)
    for arm, a in arms.items():
        row = re.search(rf"<tr><th>{arm}</th>(.*?)</tr>", page)
        assert row, arm
        cells = re.findall(r"<td[^>]*>([^<]*)</td>", row.group(1))
        assert f"{a['success_rate']:.0%}" in cells
        assert f"{a['collision_rate_blocking']:.0%}" in cells
        assert format_value(a["min_clearance_m"]) in cells
        assert str(a["trials_contact_with_h_nonnegative"]) in cells
    # findings from the rows: every arm collided in trial 1 with h >= 0; 'off' went below 0 once
    assert page.count("collided while h ≥ 0 held (trials 1)") == len(ARMS)
    assert re.search(r"off: 1 of 3 runs collided \(1 of the 1 with a blocker\), 1 with min h &lt; 0", page)
    assert "never computed an h_i" in page
    assert "trials.json: 12 runs" in page and "ibvs_gain_per_s" in page


def test_campaign_without_table(campaign_dir: tuple[Path, dict[str, object]]) -> None:
    d, _ = campaign_dir
    (d / "table.json").unlink()
    report = write_report(d)
    page = report.path.read_text()
    assert "table.json absent" in page and "campaign_min_h.png" in page


# --------------------------------------------------------------------------- errors


def _bad_record(d: Path, lines: list[str]) -> Path:
    d.mkdir(parents=True)
    (d / "record.jsonl").write_text("".join(line + "\n" for line in lines))
    return d


def test_errors_name_the_problem(tmp_path: Path, run_dir: Path) -> None:
    good = (run_dir / "record.jsonl").read_text().splitlines()
    with pytest.raises(ReportError, match="no such directory"):
        write_report(tmp_path / "missing")
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(ReportError, match="not a directory"):
        write_report(tmp_path / "file.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReportError, match=r"neither a run .* nor a campaign"):
        write_report(tmp_path / "empty")
    with pytest.raises(ReportError, match=r"record.jsonl:3: not a JSON line"):
        write_report(_bad_record(tmp_path / "corrupt", [good[0], good[1], "{nope", good[2]]))
    broken = json.loads(good[1])
    del broken["h_m"]
    with pytest.raises(ReportError, match=r"line 2: no field 'h_m'"):
        write_report(_bad_record(tmp_path / "field", [good[0], json.dumps(broken)]))
    with pytest.raises(ReportError, match="line 1: not a JSON object"):
        write_report(_bad_record(tmp_path / "list", ["[1, 2]"]))
    with pytest.raises(ReportError, match="no control cycle"):
        write_report(_bad_record(tmp_path / "no-cycles", []))
    (run_dir / "summary.json").write_text("{truncated")
    with pytest.raises(ReportError, match=r"summary.json: not valid JSON"):
        write_report(run_dir)
    (run_dir / "summary.json").write_text("[1]")
    with pytest.raises(ReportError, match=r"summary.json: not a JSON object"):
        write_report(run_dir)
    (run_dir / "summary.json").write_text("{}")
    (run_dir / "events.jsonl").write_text('{"t_s": 1}\nnot json\n')
    with pytest.raises(ReportError, match=r"events.jsonl: line 2: not a JSON line"):
        write_report(run_dir)
    with pytest.raises(ReportError, match="--out is the HTML file"):
        write_report(tmp_path / "list", tmp_path)
    assert issubclass(ReportError, VscbfError)


def test_campaign_errors(campaign_dir: tuple[Path, dict[str, object]]) -> None:
    d, _ = campaign_dir
    (d / "table.json").write_text(json.dumps({"trials": 3, "arms": [1, 2]}))
    with pytest.raises(ReportError, match=r"table.json: no per-arm table"):
        write_report(d)
    (d / "table.json").unlink()
    (d / "trials.json").write_text(json.dumps([{"trial": 0}]))
    with pytest.raises(ReportError, match=r"trials.json: row 0: not a run's row"):
        write_report(d)


# --------------------------------------------------------------------------- CLI


def test_cli(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", str(run_dir)]) == 0
    assert capsys.readouterr().out.strip() == str(run_dir / REPORT_FILE)
    out = tmp_path / "r.html"
    assert main(["report", str(run_dir), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out) and out.is_file()
    assert main(["report", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vscbf: error:") and "no such directory" in err
    (run_dir / "record.jsonl").write_text("{bad\n")
    assert main(["report", str(run_dir)]) == 2
    assert "not a JSON line" in capsys.readouterr().err


def test_plots_keep_finite_values_only(campaign_dir: tuple[Path, dict[str, object]]) -> None:
    from vscbf_service.report.html import campaign_series

    d, _ = campaign_dir
    s = campaign_series(json.loads((d / "trials.json").read_text()))
    assert s.arms == ARMS
    assert np.isinf(s.metrics["min_h"]["exact"][0]) and np.isnan(s.metrics["time_to_goal_s"]["exact"][1])
    assert s.blocking["exact"].tolist() == [False, True, False]


@pytest.mark.slow
def test_report_of_a_real_experiment(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    done = subprocess.run(
        [sys.executable, "-m", "vscbf_service.cli", "experiment", "paper", "--out", str(out)],
        capture_output=True, text=True, timeout=600, env=env, check=False,
    )
    assert done.returncode in (0, 1), done.stderr
    report = write_report(out)
    assert {f.name for f in report.figures} == RUN_PLOTS
    page = report.path.read_text()
    _assert_self_contained(page)
    summary = json.loads((out / "summary.json").read_text())
    assert format_value(summary["min_h"]) in page and format_value(summary["cycles"]) in page
