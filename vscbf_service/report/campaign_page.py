"""The report of a campaign: the per-arm table, findings, distributions, the runs."""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vscbf_service.record.run_dir import CONFIG_FILE, VERSIONS_FILE
from vscbf_service.record.run_record import RECORD_FILE
from vscbf_service.report.markup import (
    config_section,
    escape,
    figure,
    format_value,
    grid_table,
    kv_table,
    versions_section,
)
from vscbf_service.report.plots import (
    CampaignSeries,
    RunSeries,
    plot_campaign,
    plot_campaign_h,
    series_from_record,
)
from vscbf_service.report.reading import (
    TABLE_FILE,
    TRIALS_FILE,
    ReportError,
    as_float,
    read_json_file,
    read_record,
)

#: per-run records of a campaign: ``trial<NNN>-<arm>/record.jsonl``
_TRIAL_DIR = re.compile(r"^trial(\d+)-(.+)$")

#: the campaign table's columns: table.json key → heading (``rate`` columns as percentages)
_TABLE_COLUMNS = (
    ("trials", "runs"), ("success_rate", "success"), ("collision_rate", "collisions"),
    ("collision_rate_blocking", "collisions (blocked)"), ("collision_rate_free", "collisions (free)"),
    ("trials_min_h_below_0", "runs min h < 0"), ("trials_contact_with_h_nonnegative", "contact with h ≥ 0"),
    ("min_clearance_m", "min clearance [m]"), ("median_min_clearance_m", "median min clearance [m]"),
    ("median_time_to_goal_s", "median time to goal [s]"),
)


def _rate(v: Any) -> str:
    x = as_float(v)
    return "–" if math.isnan(x) else f"{x:.0%}"


def campaign_table_html(table: Mapping[str, Any]) -> str:
    """The per-arm table of ``table.json`` (every column it has; known ones first, in order)."""
    arms = table.get("arms")
    if not isinstance(arms, Mapping) or not all(isinstance(a, Mapping) for a in arms.values()):
        raise ReportError("no per-arm table ('arms': {arm: {...}})", path=TABLE_FILE)
    known = [k for k, _ in _TABLE_COLUMNS]
    extra = list(dict.fromkeys(k for a in arms.values() for k in a if k not in known))
    keys = [k for k in known if any(k in a for a in arms.values())] + extra
    heads = dict(_TABLE_COLUMNS)
    head = "".join(f"<th>{escape(heads.get(k, k))}</th>" for k in keys)
    out = ["<table>", f"<tr><th>arm</th>{head}</tr>"]
    for arm, a in arms.items():
        cells = []
        for k in keys:
            v = a.get(k)
            text = _rate(v) if "rate" in k.split("_") else format_value(_cell(v))
            cells.append(f'<td class="num">{escape(text)}</td>')
        out.append(f"<tr><th>{escape(arm)}</th>{''.join(cells)}</tr>")
    out.append("</table>")
    return "\n".join(out)


def _validate_trials(trials: Any, path: Path) -> list[Mapping[str, Any]]:
    if not isinstance(trials, list):
        raise ReportError("not a list of per-run rows", path=path)
    for i, row in enumerate(trials):
        if not isinstance(row, Mapping) or "arm" not in row or "trial" not in row:
            raise ReportError(f"row {i}: not a run's row (an object with 'trial' and 'arm')", path=path)
    return trials


def campaign_series(trials: Sequence[Mapping[str, Any]], arms: Sequence[str] | None = None) -> CampaignSeries:
    """The per-arm distributions of ``trials.json``'s rows."""
    order = list(arms) if arms else list(dict.fromkeys(str(r["arm"]) for r in trials))
    metrics: dict[str, dict[str, np.ndarray]] = {}
    blocking = {}
    for arm in order:
        rows = [r for r in trials if str(r["arm"]) == arm]
        blocking[arm] = np.array([bool(r.get("blocking", False)) for r in rows], dtype=bool)
        for metric in ("min_h", "min_clearance_m", "time_to_goal_s", "final_pixel_error_px"):
            if any(metric in r for r in rows):
                metrics.setdefault(metric, {})[arm] = np.array([as_float(r.get(metric)) for r in rows])
    return CampaignSeries(tuple(order), blocking, metrics)


def campaign_findings(trials: Sequence[Mapping[str, Any]], arms: Sequence[str]) -> list[str]:
    """Facts per arm from the rows: collisions, h < 0, contact while h ≥ 0, runs that saw no obstacle."""
    out = []
    for arm in arms:
        rows = [r for r in trials if str(r["arm"]) == arm]
        if not rows:
            continue
        hit = [r for r in rows if as_float(r.get("collisions")) > 0]
        hit_blocked = [r for r in hit if r.get("blocking")]
        blocked = [r for r in rows if r.get("blocking")]
        below = [r for r in rows if as_float(r.get("min_h")) < 0]
        unprotected = [r for r in hit if as_float(r.get("min_h")) >= 0]
        no_h = [r for r in rows if as_float(r.get("min_h")) == math.inf]
        failed = Counter(str(r.get("failure")) for r in rows if r.get("failure"))
        with_blocker = f"{len(hit_blocked)} of the {len(blocked)} with a blocker" if blocked else "no blocker"
        parts = [f"{len(hit)} of {len(rows)} runs collided ({with_blocker})"]
        parts.append(f"{len(below)} with min h < 0")
        if unprotected:
            trials_ids = ", ".join(str(r["trial"]) for r in unprotected)
            parts.append(f"{len(unprotected)} collided while h ≥ 0 held (trials {trials_ids}): geometry "
                         "that the paper's h does not protect")
        if no_h:
            parts.append(f"{len(no_h)} never computed an h_i (no obstacle seen; min h = ∞)")
        if failed:
            parts.append("failures: " + "; ".join(f"{k} ×{n}" for k, n in failed.most_common()))
        out.append(f"{arm}: " + ", ".join(parts) + ".")
    return out


def _campaign_records(run_dir: Path, size_px: tuple[int, int]) -> dict[str, list[RunSeries]]:
    runs: dict[str, list[RunSeries]] = {}
    for sub in sorted(p for p in run_dir.iterdir() if p.is_dir()):
        m = _TRIAL_DIR.match(sub.name)
        if m and (sub / RECORD_FILE).is_file():
            record = read_record(sub / RECORD_FILE, mode=m.group(2))
            runs.setdefault(m.group(2), []).append(series_from_record(record, size_px))
    return runs


def campaign_body(run_dir: Path, plots_dir: Path) -> tuple[list[str], list[Path], list[str]]:
    """A campaign directory's report sections, the PNGs drawn into ``plots_dir``, and notes."""
    table = read_json_file(run_dir / TABLE_FILE, dict)
    trials_raw = read_json_file(run_dir / TRIALS_FILE)
    config = read_json_file(run_dir / CONFIG_FILE, dict)
    versions = read_json_file(run_dir / VERSIONS_FILE, dict)
    trials = _validate_trials(trials_raw, run_dir / TRIALS_FILE) if trials_raw is not None else None
    body = ["<h2>Summary</h2>"]
    notes = []
    arms: list[str] = []
    if table is not None:
        try:
            table_html = campaign_table_html(table)
        except ReportError as error:
            raise ReportError(str(error).removeprefix(f"{TABLE_FILE}: "), path=run_dir / TABLE_FILE) from None
        head = [(k, v) for k, v in table.items() if k not in ("arms", "note")]
        if table.get("note"):
            body.append(f"<p>{escape(table['note'])}</p>")
        body.append(kv_table(head, (TABLE_FILE, "")))
        body.append("<h3>Per arm</h3>")
        body.append(table_html)
        arms = [str(a) for a in table["arms"]]
    else:
        notes.append(f"{TABLE_FILE} absent: no per-arm table")
    files: list[Path] = []
    if trials:
        arms = arms or list(dict.fromkeys(str(r["arm"]) for r in trials))
        body.insert(0, "<h2>Findings</h2><ul>"
                    + "".join(f"<li>{escape(f)}</li>" for f in campaign_findings(trials, arms)) + "</ul>")
        files.extend(plot_campaign(campaign_series(trials, arms), plots_dir))
    else:
        notes.append(f"{TRIALS_FILE} absent or empty: no per-run distributions")
    size = (640, 480)
    resolution = table.get("resolution_px") if table is not None else None
    if isinstance(resolution, list) and len(resolution) == 2:
        size = (int(resolution[0]), int(resolution[1]))
    recorded = _campaign_records(run_dir, size)
    if recorded:
        files.append(plot_campaign_h(recorded, plots_dir))
    body.append("<h2>Plots</h2>")
    body.extend(f'<p class="note">{escape(n)}</p>' for n in notes)
    body.extend(figure(f) for f in files)
    if trials:
        columns = list(dict.fromkeys(k for r in trials for k in r))
        body.append("<h2>Runs</h2>")
        body.append(f"<details><summary>{escape(TRIALS_FILE)}: {len(trials)} runs</summary>")
        body.append(grid_table(columns, [[_cell(r.get(c)) for c in columns] for r in trials]))
        body.append("</details>")
    body.append(config_section(config))
    body.append(versions_section(versions))
    return body, files, notes


def _cell(v: Any) -> Any:
    return as_float(v) if v in ("inf", "-inf") else v
