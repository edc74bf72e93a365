"""Headless Chromium for the viewer's tests and load benchmark (Selenium, no browser download).

Debian's ``chromium`` and ``chromium-driver`` packages (``.ci/run`` installs them when
missing); WebGL comes from SwiftShader, Chromium's software renderer. Network requests are
logged so a test can check that a page fetched nothing.
"""

from __future__ import annotations

import base64
import io
import json
import shutil
import tempfile
import time
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
FLAGS = ("--headless", "--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--no-first-run", "--disable-dev-shm-usage", "--hide-scrollbars")


def missing() -> str:
    """Why no browser can be started here ('' when one can)."""
    for p in (CHROMIUM, CHROMEDRIVER):
        if not Path(p).exists():
            return f"{p} not installed (apt-get install chromium chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium not installed (pip install -e .[test])"
    return ""


class Browser:
    """One headless Chromium with a fresh profile; ``close()`` (or ``with``) ends it."""

    def __init__(self, width: int = 1200, height: int = 800):
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        self.profile = tempfile.mkdtemp(prefix="logosp-chromium-")
        opts = webdriver.ChromeOptions()
        opts.binary_location = CHROMIUM
        for f in FLAGS:
            opts.add_argument(f)
        opts.add_argument(f"--window-size={width},{height}")
        opts.add_argument(f"--user-data-dir={self.profile}")
        opts.set_capability("goog:loggingPrefs", {"performance": "ALL", "browser": "ALL"})
        self.driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        try:
            self.driver.quit()
        finally:
            shutil.rmtree(self.profile, ignore_errors=True)

    def js(self, script: str, *args):
        return self.driver.execute_script(script, *args)

    def open(self, path, timeout: float = 120.0) -> float:
        """Load ``path`` and wait for the viewer's first frame; seconds from navigation."""
        t = time.perf_counter()
        self.driver.get(Path(path).resolve().as_uri())
        self.wait("return !!(window.logospViewer && (window.logospViewer.ready || "
                  "window.logospViewer.error))", timeout)
        err = self.js("return window.logospViewer.error")
        if err:
            raise RuntimeError(f"viewer failed: {err}")
        return time.perf_counter() - t

    def wait(self, condition: str, timeout: float = 120.0) -> None:
        end = time.perf_counter() + timeout
        while not self.js(condition):
            if time.perf_counter() > end:
                raise TimeoutError(f"browser: timed out after {timeout} s waiting for "
                                   f"{condition!r}")
            time.sleep(0.05)

    def call(self, method: str, *args, timeout: float = 120.0) -> None:
        """Call ``logospViewer.<method>(*args)`` and wait for the promise it returns."""
        self.js("window.__done = false; Promise.resolve(window.logospViewer[arguments[0]]"
                ".apply(null, arguments[1])).then(function () { requestAnimationFrame("
                "function () { requestAnimationFrame(function () { window.__done = true; "
                "}); }); });", method, list(args))
        self.wait("return window.__done === true", timeout)

    def screenshot(self):
        """The window as an (H, W, 3) uint8 array."""
        import numpy as np
        from PIL import Image

        png = base64.b64decode(self.driver.get_screenshot_as_base64())
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def element_screenshot(self, element_id: str):
        import numpy as np
        from PIL import Image

        el = self.driver.find_element("id", element_id)
        return np.asarray(Image.open(io.BytesIO(el.screenshot_as_png)).convert("RGB"))

    def requests(self) -> list:
        """``(url, document url)`` of every request since the last call (DevTools log)."""
        out = []
        for entry in self.driver.get_log("performance"):
            msg = json.loads(entry["message"])["message"]
            if msg.get("method") == "Network.requestWillBeSent":
                p = msg["params"]
                out.append((p["request"]["url"], p.get("documentURL", "")))
        return out
