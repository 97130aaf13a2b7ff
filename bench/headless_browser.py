"""Debian's headless chromium driven by Selenium, for bench_web.py and tests/test_web.py.

`CHROMIUM` / `CHROMEDRIVER`: the binaries (None where not installed: `apt-get install
chromium chromium-driver`); `chromium()` starts a headless browser (no sandbox: CI runs as
root) with a window large enough for the whole page, keeping the page's console log
(`driver.get_log("browser")`). Selenium is given both paths, so it
never looks for or downloads a browser of its own.
"""

from __future__ import annotations

import shutil

CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")


def chromium(width: int = 1400, height: int = 1100):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    if CHROMIUM is None or CHROMEDRIVER is None:
        raise RuntimeError("chromium and chromium-driver are not installed "
                           "(apt-get install chromium chromium-driver)")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={width},{height}"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})  # the page's console
    return webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
