"""Reading a run's or a campaign's directory for its report.

Which kind it is, its JSON files, its run record and its events, each with a
:class:`ReportError` that names the file (and the line).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vscbf_service.errors import VscbfError
from vscbf_service.record.run_record import RECORD_FILE, RunRecord, load_run_record

EVENTS_FILE = "events.jsonl"
TABLE_FILE = "table.json"
TRIALS_FILE = "trials.json"
#: the fields every line of a run record has (:class:`~vscbf_service.record.run_record.CycleRecord`)
_RECORD_FIELDS = ("t_s", "phase", "q_rad", "y_px", "y_d_px", "dy_px", "h_m", "u_nom_rad_s", "u_rad_s",
                  "theta_rel_err", "clearance_m", "clearance_per_obstacle_m", "ok", "reason")
_EVENT_FIELDS = ("t_s", "kind", "message", "level", "data")


class ReportError(VscbfError):
    """A directory cannot be reported on: missing, of no known kind, or with a corrupt file.

    The message names the file (and the line, for a JSON-lines file).
    """

    def __init__(self, message: str, *, path: str | Path | None = None):
        self.path = str(path) if path is not None else None
        super().__init__(f"{self.path}: {message}" if self.path else message)


@dataclass(frozen=True)
class Event:
    """One line of ``events.jsonl``: time ``t_s`` [s], ``kind``, ``message``, ``level``, ``data``."""

    t_s: float
    kind: str
    message: str
    level: str
    data: Any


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
            t_s=as_float(row.get("t_s")), kind=str(row.get("kind", "")), message=str(row.get("message", "")),
            level=str(row.get("level", "info")), data=data,
        ))
    return events


def as_float(v: Any) -> float:
    """A JSON number, or ``"inf"``/``"-inf"`` (as ``jsonable`` writes them) as float; null → NaN."""
    if v is None:
        return math.nan
    if isinstance(v, bool):
        return float(v)
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan
