"""The browser tests' Chromium: one per test worker (a launch is seconds of CPU on a loaded
host), each test in its own context (cookies, storage and pages of its own)."""

import shutil
from pathlib import Path

import pytest

CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]


def chromium() -> str:
    path = shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(path).exists():
        pytest.fail(
            "Chromium is needed for the operator page test and was not found "
            "(Debian/Ubuntu: apt-get install chromium)"
        )
    return path


@pytest.fixture(scope="module")
def chromium_browser():
    """One Chromium for a test file's browser tests, closed at the file's end: Playwright's
    sync API keeps an event loop running in the worker's thread while it is open, and a
    later file's asyncio.run() cannot start beside it."""
    from playwright.sync_api import sync_playwright

    executable = chromium()
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=executable, args=CHROMIUM_FLAGS)
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture
def browser(chromium_browser):
    """This test's browser context on the worker's Chromium (``new_page`` as a browser's),
    its pages a 1024 × 768 tablet unless one is set to another size, asking for reduced
    motion (the page's progress bar then jumps instead of gliding: Chromium redrew it
    through every capture)."""
    context = chromium_browser.new_context(viewport={"width": 1024, "height": 768},
                                           reduced_motion="reduce")
    try:
        yield context
    finally:
        context.close()
