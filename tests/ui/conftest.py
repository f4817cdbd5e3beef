"""Fixtures of the browser tests: Debian's chromium, headless, driven by Playwright.

The Playwright wheel ships its driver; the browser is the system's ``/usr/bin/chromium`` (``.ci/run``
installs it; ``playwright install`` is never run). One browser per test module; every ``launch``
gets a fresh temporary profile (user data dir) from Playwright. The daemons come from
``tests/server/server_util.py`` (lockstep clock, free loopback port, stopped at the end).
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "server"))

from ui_util import CHROMIUM, FLAGS


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not Path(CHROMIUM).exists():
        pytest.skip("chromium is not installed (.ci/run installs Debian's chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--headless", *FLAGS])
        try:
            yield b
        finally:
            b.close()
