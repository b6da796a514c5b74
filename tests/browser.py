"""Headless Chromium (Debian's chromium + chromium-driver) driven by Selenium, and an
image check that tells a drawn dashboard from a blank or loading page."""

from __future__ import annotations

import contextlib
import shutil
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
WIDTH, HEIGHT = 1600, 1000


def available() -> bool:
    return Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()


def _driver(profile: str):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--enable-unsafe-swiftshader",
        "--disable-dev-shm-usage",
        "--no-first-run",
        "--disable-quic",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--window-size={WIDTH},{HEIGHT}",
        f"--user-data-dir={profile}",
        "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
    ):
        opts.add_argument(flag)
    drv = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    drv.execute_cdp_cmd(
        "Emulation.setDeviceMetricsOverride",
        {"width": WIDTH, "height": HEIGHT, "deviceScaleFactor": 1, "mobile": False},
    )
    return drv


@dataclass
class ColourCount:
    pixels: int
    spread: float  # fraction of the image width between the leftmost and rightmost pixel


Colours = tuple[int, int, int] | list[tuple[int, int, int]]


def count_colour(png: bytes, rgb: Colours, tol: int = 12) -> ColourCount:
    """Pixels within ``tol`` of (any of) ``rgb`` in every channel, and their horizontal
    spread."""
    import io

    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    colours = [rgb] if isinstance(rgb, tuple) else list(rgb)
    hit = np.zeros(img.shape[:2], dtype=bool)
    for c in colours:
        hit |= np.all(np.abs(img - np.array(c)) <= tol, axis=2)
    cols = np.flatnonzero(hit.any(axis=0))
    spread = (cols[-1] - cols[0]) / img.shape[1] if cols.size else 0.0
    return ColourCount(int(hit.sum()), float(spread))


def plots_drawn(png: bytes, rgb: Colours) -> bool:
    """Lines of the colour(s) ``rgb`` were drawn: far more pixels than the legend
    swatches (about 50 px each), spread over most of the width (plots side by side)."""
    c = count_colour(png, rgb)
    return c.pixels >= 3000 and c.spread >= 0.5


@contextlib.contextmanager
def chromium() -> Iterator[Chromium]:
    """One headless Chromium (a throwaway profile) for several pages, quit on the way out."""
    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile:
        drv = _driver(profile)
        try:
            yield Chromium(drv)
        finally:
            drv.quit()


@dataclass
class Chromium:
    """A running headless Chromium: pages opened one after the other in its one tab."""

    drv: object  # selenium's webdriver.Chrome

    def screenshot_when(
        self,
        url: str,
        rgb: Colours,
        timeout: float = 150.0,
        out: Path | None = None,
        settle: float = 0.0,
        running_for: float = float("inf"),
    ) -> tuple[bytes, bool, str]:
        """Open ``url``, wait for the Rerun app, screenshot until ``plots_drawn`` or
        timeout (then until two screenshots 0.5 s apart are the same, at most ``settle``
        s more: the rest of a recording streamed in), or until the app has been running
        ``running_for`` s without drawing them.

        Returns ``(last png, drawn?, note)``; fails fast if the viewer panicked.
        """
        drv = self.drv
        drv.get(url)
        deadline = time.monotonic() + timeout
        png, note = b"", "timeout"
        running_since = None
        while time.monotonic() < deadline:
            state = drv.execute_script(
                "const h = window._handle;"
                "if (!h) return 'loading';"
                "try { if (h.has_panicked && h.has_panicked()) return 'panicked'; }"
                "catch (e) { return 'panicked'; }"
                "return 'running';"
            )
            if state == "panicked" or "Rerun crashed" in (drv.page_source or ""):
                png = drv.get_screenshot_as_png()
                note = "the web viewer panicked"
                break
            png = drv.get_screenshot_as_png()
            if state == "running" and running_since is None:
                running_since = time.monotonic()
            if state == "running" and plots_drawn(png, rgb):
                note = "drawn"
                still_by = time.monotonic() + settle
                while time.monotonic() < still_by:
                    time.sleep(0.5)
                    last, png = png, drv.get_screenshot_as_png()
                    if png == last:
                        break
                break
            if running_since is not None and time.monotonic() - running_since > running_for:
                note = f"running {running_for:g} s, not drawn"
                break
            time.sleep(0.5)
        if out is not None and png:
            out.write_bytes(png)
        return png, note == "drawn", note
