"""Reports of runs: a self-contained HTML page (:mod:`~vscbf_service.report.html`) and its plots.

:mod:`~vscbf_service.report.plots` draws the figures of a run record (h_i(t) as in the
paper's Fig. 2, the image-space path, the commands); :mod:`~vscbf_service.report.html`
assembles them with the run's summary into ``report.html``.
"""

from vscbf_service.report.html import ReportError, detect_kind, write_report
from vscbf_service.report.plots import plot_run, series_from_record

__all__ = ["ReportError", "detect_kind", "plot_run", "series_from_record", "write_report"]
