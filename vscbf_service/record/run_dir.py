"""A run directory's metadata: the configuration used and the software's versions.

Every run (``vscbf run``, ``vscbf experiment paper``, ``vscbf experiment campaign``)
writes, beside its ``record.jsonl`` and ``summary.json``:

- ``config.json``: the :class:`~vscbf_service.config.VscbfConfig` that ran, as JSON;
- ``versions.json``: :func:`software_versions`.

``vscbf report RUN_DIR`` reads them back.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

from vscbf_service.jsonable import jsonable

CONFIG_FILE = "config.json"
VERSIONS_FILE = "versions.json"
SUMMARY_FILE = "summary.json"

#: the distributions whose versions a run records (PyPI names)
_DISTRIBUTIONS = (
    "vscbf", "numpy", "scipy", "pin", "osqp", "mujoco", "opencv-python-headless",
    "eclipse-zenoh", "rosbags", "matplotlib", "pyrealsense2",
)


def software_versions() -> dict[str, Any]:
    """Python, the platform, the installed versions of the project's packages, the git commit."""
    out: dict[str, Any] = {"python": platform.python_version(), "platform": platform.platform()}
    packages: dict[str, str | None] = {}
    for name in _DISTRIBUTIONS:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    out["packages"] = packages
    out["git_commit"] = _git_commit()
    return out


def _git_commit() -> str | None:
    root = Path(__file__).resolve().parents[2]  # vscbf_service/record/run_dir.py
    if not (root / ".git").exists():
        return None
    try:
        done = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=5, check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() or None if done.returncode == 0 else None


def config_as_dict(cfg: Any) -> Any:
    """A configuration dataclass (nested) as JSON-ready data."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: config_as_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if hasattr(cfg, "as_dict") and callable(cfg.as_dict):
        return jsonable(cfg.as_dict())
    if isinstance(cfg, dict):
        return {str(k): config_as_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, list | tuple):
        return [config_as_dict(v) for v in cfg]
    if isinstance(cfg, Path):
        return str(cfg)
    return jsonable(cfg)


def write_run_metadata(run_dir: str | Path, cfg: Any, **extra: Any) -> None:
    """Write ``config.json`` (``cfg``, and ``extra`` under ``"run"``) and ``versions.json`` in ``run_dir``."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    config = {"config": config_as_dict(cfg), "run": jsonable(extra)}
    (run_dir / CONFIG_FILE).write_text(json.dumps(config, indent=2, default=str))
    (run_dir / VERSIONS_FILE).write_text(json.dumps(software_versions(), indent=2))


def read_json(path: Path) -> Any:
    """A JSON file's content, or None when it is absent."""
    return json.loads(path.read_text()) if path.exists() else None
