"""One headless Chromium per test module for the tests that look at pages (the audit and model reports, `browse`).

Driven by Playwright, pointed at the system's Chromium (Debian's `chromium` package; `.ci/run` installs it where it
is missing): with `executable_path` Playwright never downloads a browser of its own. Where either is missing the
tests skip, saying which. A test module takes the fixture by importing it:

    from tests.browser import browser  # noqa: F401  (a pytest fixture)

    def test_page(browser):
        page = browser.open("file:///tmp/report/index.html")
        page.check()   # every <img> decoded (naturalWidth > 0), no console error, no uncaught exception

`page.check()` is what every page test asserts; `page.page` is the Playwright page for the rest.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field

import pytest

#: The browser the tests drive: $PSPD_CHROMIUM, else `chromium` (Debian) or `chromium-browser` on PATH.
CHROMIUM = os.environ.get("PSPD_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
VIEWPORT = {"width": 1280, "height": 900}
TIMEOUT_MS = 15_000


def unavailable() -> str | None:
    """Why no page can be tested here, or None."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install -e '.[dev]')"
    if CHROMIUM is None:
        return "no Chromium: apt-get install chromium (or set PSPD_CHROMIUM to a Chromium binary)"
    return None


@dataclass
class OpenPage:
    """A page with what it reported: console errors, uncaught exceptions and failed requests."""

    page: object
    errors: list[str] = field(default_factory=list)

    def broken_images(self) -> list[str]:
        """The src of every <img> that did not decode, once all of them have finished loading (one look at the
        page: images a script adds meanwhile are not mistaken for broken ones)."""
        done = self.page.wait_for_function(
            "() => { const im = [...document.images]; return im.every(i => i.complete) && "
            "{broken: im.filter(i => !(i.naturalWidth > 0)).map(i => i.src)}; }", timeout=TIMEOUT_MS)
        return done.json_value()["broken"]

    def check(self, min_images: int = 1) -> int:
        """Every image loaded and no error was reported; returns the number of images."""
        broken = self.broken_images()
        assert not broken and not self.errors, f"images that did not load: {broken[:5]}; errors: {self.errors[:5]}"
        n = self.page.evaluate("document.images.length")
        assert n >= min_images, f"{n} images on the page, expected at least {min_images}"
        return n

    def screenshot(self, path, full_page: bool = False) -> None:
        self.page.screenshot(path=str(path), full_page=full_page)


class Browser:
    def __init__(self, chromium) -> None:
        self.chromium = chromium

    def open(self, url: str, wait_until: str = "load") -> OpenPage:
        page = self.chromium.new_page(viewport=VIEWPORT)
        page.set_default_timeout(TIMEOUT_MS)
        opened = OpenPage(page)
        page.on("console", lambda m: opened.errors.append(f"console: {m.text}") if m.type == "error" else None)
        page.on("pageerror", lambda e: opened.errors.append(f"uncaught: {e}"))
        page.on("requestfailed", lambda r: opened.errors.append(f"request failed: {r.url} ({r.failure})"))
        page.goto(url, wait_until=wait_until)
        return opened


@pytest.fixture(scope="module")
def browser():
    reason = unavailable()
    if reason is not None:
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM)
        try:
            yield Browser(chromium)
        finally:
            chromium.close()
