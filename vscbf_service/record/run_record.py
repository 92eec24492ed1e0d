"""The run record: one JSON line per control cycle (``record.jsonl``), and its loader.

Each line is a :class:`CycleRecord` as a JSON object. Vectors are lists, missing
values (no target in view, an obstacle not seen this cycle) are ``null``; per-obstacle
values are objects keyed by the obstacle's name. :class:`RunRecorder` writes the lines
and flushes the file at least every ``flush_period_s`` of wall time [s] (and on
close), so a record survives a crash up to the last second. :func:`load_run_record`
reads a record back into arrays (:class:`RunRecord`), one row per cycle.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any, NamedTuple

import numpy as np

RECORD_FILE = "record.jsonl"


class CycleRecord(NamedTuple):
    """One control cycle.

    ``t_s`` simulated time [s]; ``q_rad`` joint angles [rad]; ``y_px`` the tracked
    point as perceived [px] (None when not measured), ``y_d_px`` its desired pixel,
    ``dy_px`` = y − y_d; ``h_m`` each visible obstacle's h_i [m]; ``u_nom_rad_s`` and
    ``u_rad_s`` the nominal and commanded joint speeds [rad/s]; ``theta_rel_err``
    ‖θ̂ − θ‖/‖θ‖ of the tracked point's estimator against the truth; ``clearance_m``
    the true minimum clearance [m] and ``clearance_per_obstacle_m`` per obstacle;
    ``ok``/``reason`` the core's verdict (zero command when not ok).
    """

    t_s: float
    phase: str
    q_rad: Sequence[float]
    y_px: Sequence[float] | None
    y_d_px: Sequence[float] | None
    dy_px: Sequence[float] | None
    h_m: Mapping[str, float]
    u_nom_rad_s: Sequence[float]
    u_rad_s: Sequence[float]
    theta_rel_err: float | None
    clearance_m: float
    clearance_per_obstacle_m: Mapping[str, float]
    ok: bool
    reason: str
    solver_status: str
    slack: float
    target_outcome: str
    #: the field-of-view barriers of a servo cycle in ``exact`` mode [px] (MATH.md §8)
    fov_h_px: Mapping[str, float] = {}


def _clean(x: Any) -> Any:
    """JSON-ready: arrays to lists, non-finite floats to None."""
    if isinstance(x, np.ndarray):
        return [_clean(v) for v in x.tolist()]
    if isinstance(x, float | np.floating):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, Mapping):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    return x


class RunRecorder:
    """Appends :class:`CycleRecord` lines to ``path``; flushes every ``flush_period_s`` [s]."""

    def __init__(self, path: str | Path, flush_period_s: float = 1.0):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_period_s = flush_period_s
        self._fh: IO[str] | None = open(self.path, "w", encoding="utf-8")  # noqa: SIM115 (closed in close())
        self._last_flush = time.monotonic()
        self.cycles = 0

    def write(self, cycle: CycleRecord) -> None:
        """Append one cycle."""
        if self._fh is None:
            raise ValueError(f"{self.path}: the run record is closed")
        self._fh.write(json.dumps(_clean(cycle._asdict()), separators=(",", ":")) + "\n")
        self.cycles += 1
        now = time.monotonic()
        if now - self._last_flush >= self.flush_period_s:
            self._fh.flush()
            self._last_flush = now

    def close(self) -> None:
        """Flush and close the file. Idempotent."""
        if self._fh is not None:
            self._fh.flush()
            self._fh.close()
            self._fh = None

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class BackgroundWriter:
    """JSON lines appended to files by a thread of its own: the caller never touches the disk.

    :meth:`write` queues ``(file name, object)``; the thread encodes (``_clean``, then
    JSON), writes, and flushes every file at least every ``flush_period_s`` of wall time
    [s], so a crash loses at most that much. The queue holds at most ``max_pending``
    lines; beyond, lines are dropped and counted in :attr:`dropped` (a stalled disk must
    not grow the service's memory without bound). :meth:`close` writes what is queued,
    flushes and closes. An I/O error is kept in :attr:`error` and ends the thread.
    """

    def __init__(self, directory: str | Path, flush_period_s: float = 0.5, max_pending: int = 100_000):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.flush_period_s = flush_period_s
        self._q: queue.Queue[tuple[str, Any] | None] = queue.Queue(maxsize=max_pending)
        self._files: dict[str, IO[str]] = {}
        self.dropped = 0
        self.written = 0
        self.error: OSError | None = None
        self._thread = threading.Thread(target=self._run, name="run-record", daemon=True)
        self._thread.start()

    def write(self, name: str, obj: Any) -> bool:
        """Queue one line for ``directory/name``; False if it was dropped (queue full, closed)."""
        try:
            self._q.put_nowait((name, obj))
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def close(self, timeout_s: float = 5.0) -> None:
        """Write what is queued, flush and close every file (waits at most ``timeout_s``)."""
        if not self._thread.is_alive():
            return
        self._q.put(None)
        self._thread.join(timeout_s)

    def _file(self, name: str) -> IO[str]:
        fh = self._files.get(name)
        if fh is None:
            fh = self._files[name] = open(self.directory / name, "a", encoding="utf-8")  # noqa: SIM115
        return fh

    def _run(self) -> None:
        last_flush = time.monotonic()
        try:
            while True:
                try:
                    item = self._q.get(timeout=self.flush_period_s / 2)
                except queue.Empty:
                    item = ()  # type: ignore[assignment]
                if item is None:
                    break
                if item:
                    name, obj = item
                    self._file(name).write(json.dumps(_clean(obj), separators=(",", ":")) + "\n")
                    self.written += 1
                now = time.monotonic()
                if now - last_flush >= self.flush_period_s:
                    for fh in self._files.values():
                        fh.flush()
                    last_flush = now
        except OSError as error:
            self.error = error
        finally:
            for fh in self._files.values():
                try:
                    fh.flush()
                    fh.close()
                except OSError as error:
                    self.error = self.error or error
            self._files.clear()


@dataclass
class RunRecord:
    """A loaded run record as arrays, one row per cycle (NaN where a value is missing).

    ``names`` are the obstacles in order of first appearance; ``h`` (N, n_obstacles)
    [m], ``clearance_per_obstacle_m`` (N, n_obstacles) [m]; ``y_px`` and ``dy_px``
    (N, 2) [px]; ``q``, ``u_nom``, ``u`` (N, 6).
    """

    mode: str
    names: tuple[str, ...]
    t_s: np.ndarray
    phase: list[str]
    q: np.ndarray
    y_px: np.ndarray
    y_d_px: np.ndarray
    dy_px: np.ndarray
    h: np.ndarray
    u_nom: np.ndarray
    u: np.ndarray
    theta_rel_err: np.ndarray
    clearance_m: np.ndarray
    clearance_per_obstacle_m: np.ndarray
    ok: np.ndarray
    reason: list[str]

    @property
    def dy_norm_px(self) -> np.ndarray:
        """‖Δy‖ per cycle [px] (NaN where no target was measured)."""
        return np.linalg.norm(self.dy_px, axis=1)


def _vec(value: Any, n: int) -> list[float]:
    if value is None:
        return [math.nan] * n
    return [math.nan if v is None else float(v) for v in value]


def load_run_record(path: str | Path, mode: str = "") -> RunRecord:
    """Read ``record.jsonl`` (or a directory that holds one) into a :class:`RunRecord`.

    A last line without its newline (a run that crashed mid-write) is skipped; any other
    line that is not JSON raises :class:`ValueError` naming it.
    """
    path = Path(path)
    if path.is_dir():
        path = path / RECORD_FILE
    rows = []
    with open(path, encoding="utf-8") as fh:
        lines = fh.readlines()
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as error:
            if number == len(lines) and not line.endswith("\n"):
                break  # the line a crash cut short: the record up to it stands
            raise ValueError(f"{path}:{number}: not a JSON line: {error}") from error
    names: list[str] = []
    for row in rows:
        for name in row["h_m"]:
            if name not in names:
                names.append(name)
        for name in row["clearance_per_obstacle_m"]:
            if name not in names:
                names.append(name)

    def per_name(key: str) -> np.ndarray:
        out = np.full((len(rows), len(names)), np.nan)
        for i, row in enumerate(rows):
            for j, name in enumerate(names):
                v = row[key].get(name)
                if v is not None:
                    out[i, j] = v
        return out

    def nan(v: Any) -> float:
        return math.nan if v is None else float(v)

    return RunRecord(
        mode=mode,
        names=tuple(names),
        t_s=np.array([r["t_s"] for r in rows], dtype=float),
        phase=[r["phase"] for r in rows],
        q=np.array([_vec(r["q_rad"], 6) for r in rows]).reshape(-1, 6),
        y_px=np.array([_vec(r["y_px"], 2) for r in rows]).reshape(-1, 2),
        y_d_px=np.array([_vec(r["y_d_px"], 2) for r in rows]).reshape(-1, 2),
        dy_px=np.array([_vec(r["dy_px"], 2) for r in rows]).reshape(-1, 2),
        h=per_name("h_m"),
        u_nom=np.array([_vec(r["u_nom_rad_s"], 6) for r in rows]).reshape(-1, 6),
        u=np.array([_vec(r["u_rad_s"], 6) for r in rows]).reshape(-1, 6),
        theta_rel_err=np.array([nan(r["theta_rel_err"]) for r in rows]),
        clearance_m=np.array([nan(r["clearance_m"]) for r in rows]),
        clearance_per_obstacle_m=per_name("clearance_per_obstacle_m"),
        ok=np.array([bool(r["ok"]) for r in rows]),
        reason=[r["reason"] for r in rows],
    )
