"""A real browser for the report pages: headless Chromium (Debian's `chromium`) driven by selenium.

The pages are checked where a reader sees them, not as text: an image
that does not load, a broken relative link or a script error shows only in a
browser. Chromium runs with a fresh profile and no network features (no
sync, updates, QUIC or background fetches), from the file system.

`make setup` installs Chromium and its driver where they are missing; here a
missing one is an error that says so (`BrowserMissing`), never a skip:
whatever machine runs the tests can run the browser.
"""

from __future__ import annotations

import contextlib
import pathlib
import shutil
import tempfile

OPTIONS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--hide-scrollbars",
)

# What the page looks like to a reader: every image (naturalWidth 0 = not loaded), the rows of every table.
STATE_JS = """
return {
  images: Array.from(document.images).map(function (i) {
    return {src: i.getAttribute("src"), complete: i.complete, width: i.naturalWidth}; }),
  tables: Object.fromEntries(Array.from(document.querySelectorAll("table[id]")).map(function (t) {
    return [t.id, t.tBodies.length ? t.tBodies[0].rows.length : 0]; })),
  title: document.title,
  height: document.documentElement.scrollHeight
};
"""


class BrowserMissing(RuntimeError):
    """Chromium, its driver or selenium is not installed."""


def executables() -> tuple[str, str]:
    """(chromium, chromedriver) paths; BrowserMissing naming what is absent and how to install it."""
    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    try:
        import selenium  # noqa: F401
    except ImportError:
        raise BrowserMissing("selenium is not installed: run `make setup` (it is in the dev extra)") from None
    if chromium is None or driver is None:
        missing = " and ".join(n for n, p in (("chromium", chromium), ("chromedriver", driver)) if p is None)
        raise BrowserMissing(
            f"{missing} not found on PATH: run `make setup` (it installs Debian's chromium and chromium-driver)"
        )
    return chromium, driver


@contextlib.contextmanager
def chromium(width: int = 1280, height: int = 1000):
    """A headless Chromium WebDriver with a fresh profile; its browser console is readable (`console`)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    binary, driver_path = executables()
    profile = tempfile.mkdtemp(prefix="nsjax-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for o in OPTIONS:
        options.add_argument(o)
    options.add_argument(f"--user-data-dir={profile}")
    options.add_argument(f"--window-size={width},{height}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(driver_path), options=options)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def load(driver, page: pathlib.Path) -> dict:
    """Opens `page` from the file system, waits for its images, and returns what the reader sees
    (`STATE_JS`) with the browser console's messages under "console"."""
    from selenium.webdriver.support.ui import WebDriverWait

    driver.get(pathlib.Path(page).resolve().as_uri())
    WebDriverWait(driver, 30).until(
        lambda d: d.execute_script(
            "return document.readyState === 'complete' && Array.from(document.images).every(i => i.complete)"
        )
    )
    state = driver.execute_script(STATE_JS)
    state["console"] = driver.get_log("browser")
    return state


def errors(state: dict) -> list[str]:
    """The console's errors (SEVERE: failed loads, script errors)."""
    return [m["message"] for m in state["console"] if m["level"] == "SEVERE"]


def screenshot(driver, page: pathlib.Path, out: pathlib.Path, *, width: int = 1280, max_height: int = 2000) -> None:
    """A PNG of the page's top `max_height` pixels at `width` (the part a reader sees first)."""
    state = load(driver, page)
    driver.set_window_size(width, min(int(state["height"]) + 20, max_height))
    load(driver, page)
    out.parent.mkdir(parents=True, exist_ok=True)
    driver.save_screenshot(str(out))
