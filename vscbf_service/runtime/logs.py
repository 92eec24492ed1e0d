"""Structured logs to stderr, one line per record, written off the control path.

:func:`setup_logging` routes every ``logging`` record through a
:class:`~logging.handlers.QueueHandler` (the caller only appends to a queue) to a
:class:`~logging.handlers.QueueListener` thread that formats and writes to stderr, where
journald collects it. Formats:

- ``json``: one JSON object a line: ``t`` (UTC, ISO 8601), ``level``, ``logger``,
  ``msg``, and the record's ``event`` fields (``kind``, ``cause``, ``phase``, ...) when
  it carries them (``extra={"event": {...}}``);
- ``text``: ``time level logger: msg key=value ...``.

journald maps the level of a line from its ``<N>`` prefix; with ``prefix_priority``
(default when ``$JOURNAL_STREAM`` is set) each line starts with the syslog priority.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import logging.handlers
import os
import queue
import sys
from typing import IO, Any

from vscbf_service.jsonable import jsonable

_SYSLOG_PRIORITY = {"DEBUG": 7, "INFO": 6, "WARNING": 4, "ERROR": 3, "CRITICAL": 2}


class JsonFormatter(logging.Formatter):
    """A record as one JSON line (see the module docstring)."""

    def __init__(self, prefix_priority: bool = False):
        super().__init__()
        self.prefix_priority = prefix_priority

    def format(self, record: logging.LogRecord) -> str:
        """The JSON line of ``record``."""
        out: dict[str, Any] = {
            "t": dt.datetime.fromtimestamp(record.created, dt.UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        event = getattr(record, "event", None)
        if isinstance(event, dict):
            out.update({k: v for k, v in jsonable(event).items() if k not in out})
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        line = json.dumps(out, ensure_ascii=False, default=str)
        return _prefix(record, line) if self.prefix_priority else line


class TextFormatter(logging.Formatter):
    """A record as ``time level logger: msg key=value ...``."""

    def __init__(self, prefix_priority: bool = False):
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s")
        self.prefix_priority = prefix_priority

    def format(self, record: logging.LogRecord) -> str:
        """The text line of ``record``."""
        line = super().format(record)
        event = getattr(record, "event", None)
        if isinstance(event, dict):
            line += "".join(f" {k}={json.dumps(jsonable(v), default=str)}" for k, v in event.items())
        return _prefix(record, line) if self.prefix_priority else line


def _prefix(record: logging.LogRecord, line: str) -> str:
    return f"<{_SYSLOG_PRIORITY.get(record.levelname, 6)}>{line}"


def setup_logging(
    fmt: str = "json", level: str = "info", stream: IO[str] | None = None, prefix_priority: bool | None = None
) -> logging.handlers.QueueListener:
    """Route the root logger through a queue to ``stream`` (stderr); returns the started listener.

    Stop it (``listener.stop()``) at exit to write what is queued.
    """
    if prefix_priority is None:
        prefix_priority = "JOURNAL_STREAM" in os.environ
    handler = logging.StreamHandler(stream if stream is not None else sys.stderr)
    handler.setFormatter(JsonFormatter(prefix_priority) if fmt == "json" else TextFormatter(prefix_priority))
    q: queue.SimpleQueue[logging.LogRecord] = queue.SimpleQueue()
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(logging.handlers.QueueHandler(q))
    root.setLevel(level.upper())
    listener = logging.handlers.QueueListener(q, handler, respect_handler_level=False)
    listener.start()
    return listener
