"""The report of one run: the summary, what the record says, the plots, the events."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vscbf_service.record.run_dir import CONFIG_FILE, SUMMARY_FILE, VERSIONS_FILE
from vscbf_service.record.run_record import RECORD_FILE, RunRecord
from vscbf_service.report.markup import (
    config_section,
    escape,
    figure,
    flatten,
    grid_table,
    kv_table,
    versions_section,
)
from vscbf_service.report.plots import RunSeries, plot_run, series_from_record
from vscbf_service.report.reading import EVENTS_FILE, read_events, read_json_file, read_record

NO_TRUTH = "no ground truth on a real robot"


def record_statistics(record: RunRecord) -> list[tuple[str, Any]]:
    """What the record itself says: cycles, duration [s], lowest h, final ‖Δy‖, truth where known."""
    rows: list[tuple[str, Any]] = [
        ("cycles", len(record.t_s)),
        ("duration_s", float(record.t_s[-1] - record.t_s[0])),
        ("phases", list(dict.fromkeys(record.phase))),
    ]
    if np.isfinite(record.h).any():
        i, j = np.unravel_index(np.nanargmin(record.h), record.h.shape)
        rows.append(("min_h_m", float(record.h[i, j])))
        rows.append(("min_h_at", f"{record.names[j]}, t = {record.t_s[i]:.3f} s"))
    else:
        rows.append(("min_h_m", "no obstacle seen (no h_i computed)"))
    dy = record.dy_norm_px
    seen = np.flatnonzero(np.isfinite(dy))
    rows.append(("final_pixel_error_px", float(dy[seen[-1]]) if len(seen) else None))
    rows.append(("cycles_not_ok", int(np.sum(~record.ok))))
    reasons = Counter(r for r, ok in zip(record.reason, record.ok, strict=True) if not ok)
    if reasons:
        rows.append(("not_ok_reasons", dict(reasons)))
    if np.isfinite(record.theta_rel_err).any():
        last = np.flatnonzero(np.isfinite(record.theta_rel_err))[-1]
        rows.append(("theta_rel_err_final", float(record.theta_rel_err[last])))
    else:
        rows.append(("theta_rel_err_final", NO_TRUTH))
    if np.isfinite(record.clearance_m).any():
        rows.append(("min_clearance_m", float(np.nanmin(record.clearance_m))))
    else:
        rows.append(("min_clearance_m", NO_TRUTH))
    return rows


def _image_size(config: Any, default: tuple[int, int] = (640, 480)) -> tuple[int, int]:
    try:
        cam = config["config"]["camera"]
        return int(cam["width_px"]), int(cam["height_px"])
    except (KeyError, TypeError, ValueError):
        return default


def _run_mode(config: Any, summary: Any) -> str:
    """The filter mode: the run's (experiment), the summary's, else the configuration's (service)."""
    for source in (config.get("run") if isinstance(config, Mapping) else None, summary):
        if isinstance(source, Mapping) and source.get("mode"):
            return str(source["mode"])
    try:
        return str(config["config"]["filter"]["mode"])
    except (KeyError, TypeError):
        return ""


def run_figures(
    record: RunRecord, plots_dir: Path, image_size_px: tuple[int, int]
) -> tuple[list[Path], list[str]]:
    """The run's PNGs in ``plots_dir`` and notes on what was left out (no ground truth)."""
    series: RunSeries = series_from_record(record, image_size_px)
    notes = []
    has_clearance = bool(np.isfinite(record.clearance_m).any())
    has_theta = bool(np.isfinite(record.theta_rel_err).any())
    if not has_clearance:
        series = dataclasses.replace(series, clearance_m=None)
        notes.append(f"true clearance: {NO_TRUTH} (the record has none); plot omitted")
    if not has_theta:
        notes.append(f"parameter error ‖θ̂ − θ‖ / ‖θ‖: {NO_TRUTH} (the record has none); plot omitted")
    files = plot_run(series, plots_dir)
    if not has_theta:
        # plot_run always draws the θ error; without truth it is an empty frame, not a result
        empty = plots_dir / "theta_error.png"
        empty.unlink(missing_ok=True)
        files = [f for f in files if f != empty]
    return files, notes


def run_body(run_dir: Path, plots_dir: Path) -> tuple[list[str], list[Path], list[str]]:
    """A run directory's report sections, the PNGs drawn into ``plots_dir``, and notes."""
    summary = read_json_file(run_dir / SUMMARY_FILE, dict)
    config = read_json_file(run_dir / CONFIG_FILE, dict)
    versions = read_json_file(run_dir / VERSIONS_FILE, dict)
    record = read_record(run_dir / RECORD_FILE, mode=_run_mode(config, summary))
    events = read_events(run_dir / EVENTS_FILE)
    files, notes = run_figures(record, plots_dir, _image_size(config))

    body = []
    finding = summary.get("finding") if summary else None
    failure = summary.get("failure") if summary else None
    if finding:
        body.append(f'<div class="finding"><strong>Finding.</strong> {escape(finding)}</div>')
    if failure:
        body.append(f'<div class="finding"><strong>Failure.</strong> {escape(failure)}</div>')
    body.append("<h2>Summary</h2>")
    if summary is None:
        body.append(f'<p class="note">{escape(SUMMARY_FILE)} absent (the run did not finish?): '
                    "only what the record says.</p>")
    else:
        rows = [(k, v) for k, v in flatten(summary) if k not in ("finding", "failure", "plots")]
        body.append(kv_table(rows, (SUMMARY_FILE, "")))
    body.append("<h3>From the record</h3>")
    body.append(kv_table(record_statistics(record), (RECORD_FILE, "")))
    body.append("<h2>Plots</h2>")
    for note in notes:
        body.append(f'<p class="note">{escape(note)}</p>')
    body.extend(figure(f) for f in files)
    if (run_dir / EVENTS_FILE).exists():
        body.append("<h2>Events</h2>")
        if events:
            body.append(grid_table(
                ("t [s]", "level", "kind", "message", "data"),
                [(ev.t_s, ev.level, ev.kind, ev.message,
                  "" if ev.data is None else json.dumps(ev.data, separators=(",", ":"))) for ev in events],
                [ev.level.lower() for ev in events],
            ))
        else:
            body.append(f'<p class="note">{escape(EVENTS_FILE)} has no event.</p>')
    body.append(config_section(config))
    body.append(versions_section(versions))
    return body, files, notes
