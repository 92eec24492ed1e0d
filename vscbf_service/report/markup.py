"""The report's HTML: values as text, tables, embedded figures, the page and its style."""

from __future__ import annotations

import base64
import datetime
import html
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from vscbf_service.record.run_dir import CONFIG_FILE, VERSIONS_FILE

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


def flatten(d: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """Rows ``(dotted key, value)``: a mapping of plain values opens into ``key.sub`` rows."""
    rows: list[tuple[str, Any]] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v and all(not isinstance(x, Mapping | list) for x in v.values()) \
                and key != "failure_reasons":
            rows.extend(flatten(v, f"{key}."))
        else:
            rows.append((key, v))
    return rows


def escape(text: Any) -> str:
    """``text`` as HTML text (quotes escaped too: safe in attributes)."""
    return html.escape(str(text), quote=True)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


_NUM_TD = '<td class="num">'


def kv_table(rows: Iterable[tuple[str, Any]], header: tuple[str, str] = ("", "")) -> str:
    """A two-column table of ``(key, value)`` rows, numbers right-aligned."""
    out = ["<table>"]
    if any(header):
        out.append(f"<tr><th>{escape(header[0])}</th><th>{escape(header[1])}</th></tr>")
    for k, v in rows:
        cls = ' class="num"' if _is_number(v) else ""
        out.append(f"<tr><th>{escape(k)}</th><td{cls}>{escape(format_value(v))}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def grid_table(
    columns: Sequence[str], rows: Iterable[Sequence[Any]], row_classes: Sequence[str] = ()
) -> str:
    """A table with ``columns`` headings; ``row_classes`` style rows (``warning``, ``error``)."""
    out = ["<table>", "<tr>" + "".join(f"<th>{escape(c)}</th>" for c in columns) + "</tr>"]
    for i, row in enumerate(rows):
        cls = f' class="{escape(row_classes[i])}"' if i < len(row_classes) and row_classes[i] else ""
        cells = "".join(
            (_NUM_TD if _is_number(v) else "<td>") + f"{escape(format_value(v))}</td>" for v in row
        )
        out.append(f"<tr{cls}>{cells}</tr>")
    out.append("</table>")
    return "\n".join(out)


def figure(path: Path) -> str:
    """The PNG at ``path`` embedded as a data URI, with its caption."""
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    caption = _CAPTIONS.get(path.name, path.stem)
    return (f'<figure><img alt="{escape(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{escape(path.name)}: {escape(caption)}</figcaption></figure>")


def json_details(title: str, value: Any) -> str:
    """``value`` as indented JSON, folded under ``title``."""
    text = escape(json.dumps(value, indent=2))
    return f"<details><summary>{escape(title)}</summary><pre>{text}</pre></details>"


def versions_section(versions: Any) -> str:
    """The software versions the run recorded (``versions.json``), or a note that it did not."""
    out = ["<h2>Software versions</h2>"]
    if versions is None:
        out.append(f'<p class="note">{escape(VERSIONS_FILE)} absent: '
                   "the run did not record its versions.</p>")
    else:
        head = [(k, v) for k, v in versions.items() if k != "packages"]
        out.append(kv_table(head))
        packages = versions.get("packages")
        if isinstance(packages, Mapping):
            out.append(grid_table(("package", "version"),
                                   [(k, "not installed" if v is None else v) for k, v in packages.items()]))
    return "\n".join(out)


def config_section(config: Any) -> str:
    """The run's settings and the configuration it used (``config.json``), or a note that it has none."""
    out = ["<h2>Configuration</h2>"]
    if config is None:
        out.append(f'<p class="note">{escape(CONFIG_FILE)} absent: '
                   "the run did not record its configuration.</p>")
        return "\n".join(out)
    run = config.get("run") if isinstance(config, Mapping) else None
    if isinstance(run, Mapping) and run:
        out.append(kv_table(run.items(), ("run", "")))
    body = config.get("config", config) if isinstance(config, Mapping) else config
    out.append(json_details(f"{CONFIG_FILE}: the configuration used", body))
    return "\n".join(out)


def page(title: str, body: Sequence[str]) -> str:
    """The whole HTML document: ``title``, the style inline, the ``body`` parts in order."""
    made = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    return "\n".join([
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{escape(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{escape(title)}</h1>",
        f'<p class="note">report written {escape(made)} by vscbf report</p>',
        *body,
        "</body></html>",
        "",
    ])
