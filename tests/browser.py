"""Headless Chromium for the dashboard tests: the browser and the screenshots they save.

Debian's ``chromium`` driven by Playwright (``bash deploy/setup.sh --dev`` installs
both). Screenshots go to a pytest temporary directory, and also to
``tests/artifacts/`` when ``VSCBF_ARTIFACTS`` is set.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")
ROOT = Path(__file__).resolve().parent.parent


def launch_browser() -> Iterator[Any]:
    """Yield a headless Chromium (a Playwright ``Browser``), closed afterwards; skip without one."""
    if not CHROMIUM.exists():
        pytest.skip("/usr/bin/chromium is absent (Debian's chromium: bash deploy/setup.sh --dev)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                              args=["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"])
        try:
            yield b
        finally:
            b.close()


def screenshot_saver(tmp_path_factory: pytest.TempPathFactory, prefix: str) -> Callable[[Any, str], Path]:
    """``save(page, name)``: a full-page screenshot ``<prefix>-<name>.png``, its path (size checked)."""
    dirs = [tmp_path_factory.mktemp(f"{prefix}-screenshots")]
    if os.environ.get("VSCBF_ARTIFACTS"):
        dirs.append(ROOT / "tests" / "artifacts")
        dirs[-1].mkdir(parents=True, exist_ok=True)

    def save(page: Any, name: str) -> Path:
        path = dirs[0] / f"{prefix}-{name}.png"
        page.screenshot(path=str(path), full_page=True)
        for extra in dirs[1:]:
            shutil.copy(path, extra / path.name)
        assert path.stat().st_size > 10_000
        return path

    return save


def page_without_errors(browser: Any, url: str | None = None) -> Iterator[Any]:
    """Yield a new page (1400x1000; at ``url`` if given); afterwards, assert it raised no script error."""
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    try:
        if url is not None:
            pg.goto(url)
        yield pg
    finally:
        context.close()
    assert errors == [], errors


def text_of(page: Any, element_id: str) -> str:
    """The text content of the element with ``element_id``."""
    return str(page.evaluate(f"document.getElementById('{element_id}').textContent"))
