"""Headless Debian Chromium for the annotation page's end-to-end test and its screenshot.

Uses Debian's `chromium` and `chromium-driver` packages through selenium (the test extra); no
browser is downloaded. `make test` installs the packages when they are missing.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

__all__ = ["CHROMIUM_FLAGS", "find_chromium", "headless_chromium"]

#: Flags for a quiet, offline, throw-away browser (ours).
CHROMIUM_FLAGS = (
    "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--disable-dev-shm-usage", "--hide-scrollbars", "--force-device-scale-factor=1",
)


def find_chromium() -> tuple[str | None, str | None]:
    """(chromium binary, chromedriver binary), each None when not installed."""
    browser = next((p for p in (shutil.which("chromium"), "/usr/bin/chromium") if p and os.path.exists(p)), None)
    driver = next((p for p in (shutil.which("chromedriver"), "/usr/bin/chromedriver") if p and os.path.exists(p)), None)
    return browser, driver


def headless_chromium(user_data_dir, *, window=(1400, 860)):
    """A selenium Chrome WebDriver on Debian's headless Chromium with a fresh profile.

    Raises RuntimeError when chromium or chromedriver is missing.
    """
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    browser, driver = find_chromium()
    if browser is None or driver is None:
        raise RuntimeError("Debian's chromium and chromium-driver are not installed "
                           "(apt-get install -y chromium chromium-driver)")
    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for flag in CHROMIUM_FLAGS:
        opts.add_argument(flag)
    opts.add_argument(f"--user-data-dir={Path(user_data_dir).resolve()}")
    opts.add_argument(f"--window-size={int(window[0])},{int(window[1])}")
    return webdriver.Chrome(service=Service(executable_path=driver), options=opts)
