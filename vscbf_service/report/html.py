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

from dataclasses import dataclass
from pathlib import Path

from vscbf_service.report.campaign_page import campaign_body, campaign_series, campaign_table_html
from vscbf_service.report.markup import escape, format_value, page
from vscbf_service.report.reading import ReportError, detect_kind
from vscbf_service.report.run_page import NO_TRUTH, record_statistics, run_body, run_figures

__all__ = [
    "NO_TRUTH", "REPORT_FILE", "Report", "ReportError", "campaign_series", "campaign_table_html",
    "detect_kind", "format_value", "plots_dir_for", "record_statistics", "run_figures", "write_report",
]

REPORT_FILE = "report.html"


@dataclass(frozen=True)
class Report:
    """A written report: ``path`` of the HTML, ``kind`` (``"run"`` or ``"campaign"``), the PNG ``figures``."""

    path: Path
    kind: str
    figures: tuple[Path, ...]
    notes: tuple[str, ...]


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
        body, files, notes = run_body(run_dir, plots_dir)
        title = f"vscbf run {run_dir.resolve().name}"
    else:
        body, files, notes = campaign_body(run_dir, plots_dir)
        title = f"vscbf campaign {run_dir.resolve().name}"
    out_path.parent.mkdir(parents=True, exist_ok=True)
    header = f'<p>{escape(kind)} directory <code>{escape(run_dir.resolve())}</code></p>'
    try:
        out_path.write_text(page(title, [header, *body]), encoding="utf-8")
    except OSError as error:
        raise ReportError(f"cannot write the report: {error}", path=out_path) from error
    return Report(out_path, kind, tuple(files), tuple(notes))
