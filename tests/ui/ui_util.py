"""Helpers of the browser tests: the chromium executable, its flags, pages with their console log."""

from __future__ import annotations

import shutil
from typing import Any

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = [
    "--no-sandbox",  # the tests may run as root
    # WebGL on SwiftShader through ANGLE directly: with --disable-gpu each Playwright action waited
    # about 1.5 s for a frame on a loaded 2-core machine (0.1 s this way), the same software renderer
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    # the page composited in software, as chromium does on a machine without a GPU: compositing
    # through SwiftShader cost an open dashboard ~30 % of a core more (benchmarks/bench_dashboard.py)
    "--disable-gpu-compositing",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


class PageLog:
    """Console errors and uncaught exceptions of one page."""

    def __init__(self, page: Any) -> None:
        self.errors: list[str] = []
        page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))
        page.on("pageerror", lambda e: self.errors.append(f"uncaught: {e}"))


def open_page(browser: Any, url: str, width: int = 1400, height: int = 900) -> tuple[Any, PageLog]:
    page = browser.new_page(viewport={"width": width, "height": height})
    log = PageLog(page)
    page.goto(url)
    return page, log
