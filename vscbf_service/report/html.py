"""``vscbf report RUN_DIR``: a self-contained HTML report of a run or a campaign.

A *run* directory holds ``record.jsonl`` (:mod:`vscbf_service.record.run_record`) and, when the
run finished, ``summary.json``; ``config.json`` and ``versions.json``
(:mod:`vscbf_service.record.run_dir`); the service's runs also ``events.jsonl`` (one event per
line: ``t_s``, ``kind``, ``message``, ``level``, ``data``). A *campaign* directory
(``vscbf experiment campaign``) holds ``table.json`` and ``trials.json`` and possibly
per-run records in ``trial<NNN>-<arm>/record.jsonl``.

:func:`write_report` draws the plots (:mod:`vscbf_service.report.plots`) as PNG files into a
directory beside the report (``report_plots/`` for ``report.html``) and writes the HTML
with every image embedded as a base64 data URI and the style inline: the file can be
mailed or archived on its own. A record without ground truth (a real robot: no θ
error, no true clearance) gives a report without those plots, and says so.
"""

from __future__ import annotations

import base64
import dataclasses
import datetime
import html
import json
import math
import re
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vscbf_service.errors import VscbfError
from vscbf_service.record.run_dir import CONFIG_FILE, SUMMARY_FILE, VERSIONS_FILE
from vscbf_service.record.run_record import RECORD_FILE, RunRecord, load_run_record
from vscbf_service.report.plots import (
    CampaignSeries,
    RunSeries,
    plot_campaign,
    plot_campaign_h,
    plot_run,
    series_from_record,
)

REPORT_FILE = "report.html"
EVENTS_FILE = "events.jsonl"
TABLE_FILE = "table.json"
TRIALS_FILE = "trials.json"
#: per-run records of a campaign: ``trial<NNN>-<arm>/record.jsonl``
_TRIAL_DIR = re.compile(r"^trial(\d+)-(.+)$")
#: the fields every line of a run record has (:class:`~vscbf_service.record.run_record.CycleRecord`)
_RECORD_FIELDS = ("t_s", "phase", "q_rad", "y_px", "y_d_px", "dy_px", "h_m", "u_nom_rad_s", "u_rad_s",
                  "theta_rel_err", "clearance_m", "clearance_per_obstacle_m", "ok", "reason")
_EVENT_FIELDS = ("t_s", "kind", "message", "level", "data")
NO_TRUTH = "no ground truth on a real robot"

_CAPTIONS = {
    "h.png": "h_i(t) per obstacle, as in the paper's Fig. 2 (h_i ≥ 0 is the safe set)",
    "pixel_error.png": "‖Δy‖(t), the image error of the tracked point",
    "image_trajectory.png": "the tracked point's trajectory in the image, per phase",
    "theta_error.png": "parameter error ‖θ̂ − θ‖ / ‖θ‖ of the target's estimator against the truth",
    "joint_speeds.png": "nominal û against filtered u joint speeds",
    "clearance.png": "true minimum clearance (gripper, camera, flange to the obstacles)",
    "campaign_min_h.png": "lowest h_i of each run, per arm",
    "campaign_min_clearance.png": "lowest true clearance of each run, per arm",
    "campaign_time_to_goal.png": "time to goal of each run, per arm",
    "campaign_final_pixel_error.png": "final image error of each run, per arm",
    "campaign_h.png": "lowest h_i(t) of every recorded run, per arm",
}

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;
max-width:62em;padding:0 1em;color:#1d1d1f;line-height:1.4}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:left;vertical-align:top}
th{background:#f2f2f2}td.num{text-align:right;font-variant-numeric:tabular-nums}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:.9em;color:#555}
pre{background:#f7f7f7;padding:.6em;overflow-x:auto;font-size:.85em}
.finding{background:#fff4e5;border-left:4px solid #f0a020;padding:.5em 1em}
.note{color:#666;font-style:italic}
tr.warning td{background:#fff8e1}tr.error td{background:#fdecea}
"""


class ReportError(VscbfError):
    """A directory cannot be reported on: missing, of no known kind, or with a corrupt file.

    The message names the file (and the line, for a JSON-lines file).
    """

    def __init__(self, message: str, *, path: str | Path | None = None):
        self.path = str(path) if path is not None else None
        super().__init__(f"{self.path}: {message}" if self.path else message)


@dataclass(frozen=True)
class Report:
    """A written report: ``path`` of the HTML, ``kind`` (``"run"`` or ``"campaign"``), the PNG ``figures``."""

    path: Path
    kind: str
    figures: tuple[Path, ...]
    notes: tuple[str, ...]


@dataclass(frozen=True)
class Event:
    """One line of ``events.jsonl``: time ``t_s`` [s], ``kind``, ``message``, ``level``, ``data``."""

    t_s: float
    kind: str
    message: str
    level: str
    data: Any


# --------------------------------------------------------------------------- reading


def detect_kind(run_dir: str | Path) -> str:
    """``"campaign"`` (``table.json`` or ``trials.json``) or ``"run"`` (``record.jsonl``).

    Raises :class:`ReportError` for a missing directory or one that is neither.
    """
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise ReportError("no such directory", path=run_dir)
    if not run_dir.is_dir():
        raise ReportError("not a directory (give the run's or the campaign's directory)", path=run_dir)
    if (run_dir / TABLE_FILE).is_file() or (run_dir / TRIALS_FILE).is_file():
        return "campaign"
    if (run_dir / RECORD_FILE).is_file():
        return "run"
    raise ReportError(
        f"neither a run (no {RECORD_FILE}) nor a campaign (no {TABLE_FILE} or {TRIALS_FILE})", path=run_dir
    )


def read_json_file(path: Path, kind: type = object) -> Any:
    """A JSON file's content, None when absent; :class:`ReportError` when it is not JSON or not a ``kind``."""
    if not path.exists():
        return None
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ReportError(f"not valid JSON: {error}", path=path) from error
    if not isinstance(value, kind):
        raise ReportError(f"not a JSON {'object' if kind is dict else kind.__name__}", path=path)
    return value


def read_record(path: Path, mode: str = "") -> RunRecord:
    """Load a run record; :class:`ReportError` naming the line for a corrupt or empty one."""
    try:
        record = load_run_record(path, mode=mode)
    except ValueError as error:  # load_run_record names the file and the line
        raise ReportError(f"corrupt run record: {error}") from error
    except (KeyError, TypeError, AttributeError) as error:
        raise ReportError(_record_line_problem(path), path=path) from error
    except OSError as error:
        raise ReportError(f"cannot read the run record: {error}", path=path) from error
    if len(record.t_s) == 0:
        raise ReportError("the run record has no control cycle", path=path)
    return record


def _record_line_problem(path: Path) -> str:
    """Which line of a JSON-valid record lacks a field or is not an object (the loader does not say)."""
    with open(path, encoding="utf-8") as fh:
        for number, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if not isinstance(row, dict):
                return f"line {number}: not a JSON object but {type(row).__name__}"
            missing = [f for f in _RECORD_FIELDS if f not in row]
            if missing:
                return f"line {number}: no field {', '.join(repr(f) for f in missing)}"
            for key in ("h_m", "clearance_per_obstacle_m"):
                if not isinstance(row[key], dict):
                    return f"line {number}: {key} is not an object of per-obstacle values"
    return "a line of the run record does not have the run record's fields"


def read_events(path: Path) -> list[Event]:
    """``events.jsonl`` as events (a last line cut short by a crash is skipped)."""
    if not path.exists():
        return []
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    events = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as error:
            if number == len(lines) and not line.endswith("\n"):
                break
            raise ReportError(f"line {number}: not a JSON line: {error}", path=path) from error
        if not isinstance(row, dict):
            raise ReportError(f"line {number}: not a JSON object", path=path)
        data = row.get("data")
        # keys beyond the five are kept with the data rather than dropped from the log
        extra = {k: v for k, v in row.items() if k not in _EVENT_FIELDS}
        if extra:
            data = extra if data is None else {**extra, "data": data}
        events.append(Event(
            t_s=_as_float(row.get("t_s")), kind=str(row.get("kind", "")), message=str(row.get("message", "")),
            level=str(row.get("level", "info")), data=data,
        ))
    return events


def _as_float(v: Any) -> float:
    """A JSON number, or ``"inf"``/``"-inf"`` (as ``jsonable`` writes them) as float; null → NaN."""
    if v is None:
        return math.nan
    if isinstance(v, bool):
        return float(v)
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


# --------------------------------------------------------------------------- formatting


def format_value(v: Any) -> str:
    """A summary value as text: floats to 6 significant digits, ``yes``/``no``, ``–`` for none."""
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if math.isnan(v):
            return "–"
        return f"{v:.6g}"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, Mapping):
        return ", ".join(f"{k}: {format_value(x)}" for k, x in v.items()) or "none"
    if isinstance(v, list | tuple):
        return ", ".join(format_value(x) for x in v) or "none"
    return str(v)


def _flatten(d: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    rows: list[tuple[str, Any]] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v and all(not isinstance(x, Mapping | list) for x in v.values()) \
                and key != "failure_reasons":
            rows.extend(_flatten(v, f"{key}."))
        else:
            rows.append((key, v))
    return rows


def _e(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


_NUM_TD = '<td class="num">'


def _kv_table(rows: Iterable[tuple[str, Any]], header: tuple[str, str] = ("", "")) -> str:
    out = ["<table>"]
    if any(header):
        out.append(f"<tr><th>{_e(header[0])}</th><th>{_e(header[1])}</th></tr>")
    for k, v in rows:
        cls = ' class="num"' if _is_number(v) else ""
        out.append(f"<tr><th>{_e(k)}</th><td{cls}>{_e(format_value(v))}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def _grid_table(
    columns: Sequence[str], rows: Iterable[Sequence[Any]], row_classes: Sequence[str] = ()
) -> str:
    out = ["<table>", "<tr>" + "".join(f"<th>{_e(c)}</th>" for c in columns) + "</tr>"]
    for i, row in enumerate(rows):
        cls = f' class="{_e(row_classes[i])}"' if i < len(row_classes) and row_classes[i] else ""
        cells = "".join(
            (_NUM_TD if _is_number(v) else "<td>") + f"{_e(format_value(v))}</td>" for v in row
        )
        out.append(f"<tr{cls}>{cells}</tr>")
    out.append("</table>")
    return "\n".join(out)


def _figure(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    caption = _CAPTIONS.get(path.name, path.stem)
    return (f'<figure><img alt="{_e(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{_e(path.name)}: {_e(caption)}</figcaption></figure>")


def _json_details(title: str, value: Any) -> str:
    return (f"<details><summary>{_e(title)}</summary><pre>{_e(json.dumps(value, indent=2))}</pre></details>")


def _versions_section(versions: Any) -> str:
    out = ["<h2>Software versions</h2>"]
    if versions is None:
        out.append(f'<p class="note">{_e(VERSIONS_FILE)} absent: the run did not record its versions.</p>')
    else:
        head = [(k, v) for k, v in versions.items() if k != "packages"]
        out.append(_kv_table(head))
        packages = versions.get("packages")
        if isinstance(packages, Mapping):
            out.append(_grid_table(("package", "version"),
                                   [(k, "not installed" if v is None else v) for k, v in packages.items()]))
    return "\n".join(out)


def _config_section(config: Any) -> str:
    out = ["<h2>Configuration</h2>"]
    if config is None:
        out.append(f'<p class="note">{_e(CONFIG_FILE)} absent: the run did not record its configuration.</p>')
        return "\n".join(out)
    run = config.get("run") if isinstance(config, Mapping) else None
    if isinstance(run, Mapping) and run:
        out.append(_kv_table(run.items(), ("run", "")))
    body = config.get("config", config) if isinstance(config, Mapping) else config
    out.append(_json_details(f"{CONFIG_FILE}: the configuration used", body))
    return "\n".join(out)


def _page(title: str, body: Sequence[str]) -> str:
    made = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    return "\n".join([
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
        f'<p class="note">report written {_e(made)} by vscbf report</p>',
        *body,
        "</body></html>",
        "",
    ])


# --------------------------------------------------------------------------- run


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


def _run_body(run_dir: Path, plots_dir: Path) -> tuple[list[str], list[Path], list[str]]:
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
        body.append(f'<div class="finding"><strong>Finding.</strong> {_e(finding)}</div>')
    if failure:
        body.append(f'<div class="finding"><strong>Failure.</strong> {_e(failure)}</div>')
    body.append("<h2>Summary</h2>")
    if summary is None:
        body.append(f'<p class="note">{_e(SUMMARY_FILE)} absent (the run did not finish?): '
                    "only what the record says.</p>")
    else:
        rows = [(k, v) for k, v in _flatten(summary) if k not in ("finding", "failure", "plots")]
        body.append(_kv_table(rows, (SUMMARY_FILE, "")))
    body.append("<h3>From the record</h3>")
    body.append(_kv_table(record_statistics(record), (RECORD_FILE, "")))
    body.append("<h2>Plots</h2>")
    for note in notes:
        body.append(f'<p class="note">{_e(note)}</p>')
    body.extend(_figure(f) for f in files)
    if (run_dir / EVENTS_FILE).exists():
        body.append("<h2>Events</h2>")
        if events:
            body.append(_grid_table(
                ("t [s]", "level", "kind", "message", "data"),
                [(ev.t_s, ev.level, ev.kind, ev.message,
                  "" if ev.data is None else json.dumps(ev.data, separators=(",", ":"))) for ev in events],
                [ev.level.lower() for ev in events],
            ))
        else:
            body.append(f'<p class="note">{_e(EVENTS_FILE)} has no event.</p>')
    body.append(_config_section(config))
    body.append(_versions_section(versions))
    return body, files, notes


# --------------------------------------------------------------------------- campaign

#: the campaign table's columns: table.json key → heading (``rate`` columns as percentages)
_TABLE_COLUMNS = (
    ("trials", "runs"), ("success_rate", "success"), ("collision_rate", "collisions"),
    ("collision_rate_blocking", "collisions (blocked)"), ("collision_rate_free", "collisions (free)"),
    ("trials_min_h_below_0", "runs min h < 0"), ("trials_contact_with_h_nonnegative", "contact with h ≥ 0"),
    ("min_clearance_m", "min clearance [m]"), ("median_min_clearance_m", "median min clearance [m]"),
    ("median_time_to_goal_s", "median time to goal [s]"),
)


def _rate(v: Any) -> str:
    x = _as_float(v)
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
    out = ["<table>", "<tr><th>arm</th>" + "".join(f"<th>{_e(heads.get(k, k))}</th>" for k in keys) + "</tr>"]
    for arm, a in arms.items():
        cells = []
        for k in keys:
            v = a.get(k)
            text = _rate(v) if "rate" in k.split("_") else format_value(_cell(v))
            cells.append(f'<td class="num">{_e(text)}</td>')
        out.append(f"<tr><th>{_e(arm)}</th>{''.join(cells)}</tr>")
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
                metrics.setdefault(metric, {})[arm] = np.array([_as_float(r.get(metric)) for r in rows])
    return CampaignSeries(tuple(order), blocking, metrics)


def campaign_findings(trials: Sequence[Mapping[str, Any]], arms: Sequence[str]) -> list[str]:
    """Facts per arm from the rows: collisions, h < 0, contact while h ≥ 0, runs that saw no obstacle."""
    out = []
    for arm in arms:
        rows = [r for r in trials if str(r["arm"]) == arm]
        if not rows:
            continue
        hit = [r for r in rows if _as_float(r.get("collisions")) > 0]
        hit_blocked = [r for r in hit if r.get("blocking")]
        blocked = [r for r in rows if r.get("blocking")]
        below = [r for r in rows if _as_float(r.get("min_h")) < 0]
        unprotected = [r for r in hit if _as_float(r.get("min_h")) >= 0]
        no_h = [r for r in rows if _as_float(r.get("min_h")) == math.inf]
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


def _campaign_body(run_dir: Path, plots_dir: Path) -> tuple[list[str], list[Path], list[str]]:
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
            body.append(f"<p>{_e(table['note'])}</p>")
        body.append(_kv_table(head, (TABLE_FILE, "")))
        body.append("<h3>Per arm</h3>")
        body.append(table_html)
        arms = [str(a) for a in table["arms"]]
    else:
        notes.append(f"{TABLE_FILE} absent: no per-arm table")
    files: list[Path] = []
    if trials:
        arms = arms or list(dict.fromkeys(str(r["arm"]) for r in trials))
        body.insert(0, "<h2>Findings</h2><ul>"
                    + "".join(f"<li>{_e(f)}</li>" for f in campaign_findings(trials, arms)) + "</ul>")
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
    body.extend(f'<p class="note">{_e(n)}</p>' for n in notes)
    body.extend(_figure(f) for f in files)
    if trials:
        columns = list(dict.fromkeys(k for r in trials for k in r))
        body.append("<h2>Runs</h2>")
        body.append(f"<details><summary>{_e(TRIALS_FILE)}: {len(trials)} runs</summary>")
        body.append(_grid_table(columns, [[_cell(r.get(c)) for c in columns] for r in trials]))
        body.append("</details>")
    body.append(_config_section(config))
    body.append(_versions_section(versions))
    return body, files, notes


def _cell(v: Any) -> Any:
    return _as_float(v) if v in ("inf", "-inf") else v


# --------------------------------------------------------------------------- entry point


def plots_dir_for(out: Path) -> Path:
    """Where the PNGs of report ``out`` go: ``<stem>_plots/`` beside it."""
    return out.with_name(f"{out.stem}_plots")


def write_report(run_dir: str | Path, out: str | Path | None = None) -> Report:
    """Write the HTML report of a run or campaign directory (default ``RUN_DIR/report.html``).

    Raises :class:`ReportError` (a :class:`~vscbf_service.errors.VscbfError`) naming the
    problem: a missing directory, one with neither a record nor a campaign table, a
    corrupt record line or JSON file.
    """
    run_dir = Path(run_dir)
    kind = detect_kind(run_dir)
    out_path = Path(out) if out is not None else run_dir / REPORT_FILE
    if out_path.is_dir():
        raise ReportError("is a directory; --out is the HTML file to write", path=out_path)
    plots_dir = plots_dir_for(out_path)
    if kind == "run":
        body, files, notes = _run_body(run_dir, plots_dir)
        title = f"vscbf run {run_dir.resolve().name}"
    else:
        body, files, notes = _campaign_body(run_dir, plots_dir)
        title = f"vscbf campaign {run_dir.resolve().name}"
    out_path.parent.mkdir(parents=True, exist_ok=True)
    header = f'<p>{_e(kind)} directory <code>{_e(run_dir.resolve())}</code></p>'
    try:
        out_path.write_text(_page(title, [header, *body]), encoding="utf-8")
    except OSError as error:
        raise ReportError(f"cannot write the report: {error}", path=out_path) from error
    return Report(out_path, kind, tuple(files), tuple(notes))
