"""The page at / in a real headless Chromium against a real `mvcap run`: it loads, markers move, the camera
tiles show health, and the record button starts and stops a take that then appears in the list."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests import waiting
from tests.test_e2e import mvcap_run, write_config

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.e2e,
    pytest.mark.skipif(
        CHROMIUM is None or CHROMEDRIVER is None, reason="chromium / chromedriver not installed"
    ),
]


def chromium_options(profile: Path, window: str = "1280,900") -> Any:
    """Debian's Chromium, headless, with nothing reaching out to the (closed) network."""
    from selenium import webdriver

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for flag in (
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        f"--user-data-dir={profile}", f"--window-size={window}",
    ):  # fmt: skip
        opts.add_argument(flag)
    return opts


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[Any]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = chromium_options(tmp_path / "chromium-profile")
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=opts)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


def wait_until(pred: Callable[[], Any], timeout_s: float = 20.0, what: str = "condition") -> Any:
    return waiting.wait_until(
        pred, timeout_s, what, poll_s=0.1, ignore=(Exception,)
    )  # the DOM may be mid-update


def recording_frames(base: str) -> int:
    """Frames of the take being recorded now (0 if none)."""
    takes = httpx.get(f"{base}/api/v1/recordings", timeout=5).json()
    return max((int(t["frames"]) for t in takes if t["state"] == "recording"), default=0)


def test_page_shows_moving_markers_camera_health_and_records_a_take(browser: Any, tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By

    with mvcap_run(write_config(tmp_path, cameras=4, fps=30.0)) as (_proc, base):
        browser.get(base + "/")
        assert "mvcap" in browser.title
        live = browser.find_element(By.ID, "live")
        wait_until(lambda: int(live.get_attribute("data-frames")) >= 20, what="20 frames received")
        p1 = json.loads(wait_until(lambda: live.get_attribute("data-first-p"), what="a marker"))
        wait_until(lambda: int(live.get_attribute("data-frames")) >= 40, what="40 frames received")
        p2 = json.loads(live.get_attribute("data-first-p"))
        assert p1 != p2, "markers move"
        assert int(live.get_attribute("data-markers")) > 0

        tiles = wait_until(
            lambda: browser.find_elements(By.CSS_SELECTOR, ".camera-tile"), what="camera tiles"
        )
        assert len(tiles) == 4
        wait_until(
            lambda: all(t.get_attribute("data-connected") == "true" for t in browser.find_elements(By.CSS_SELECTOR, ".camera-tile")),
            what="all cameras connected",
        )  # fmt: skip
        # The page re-renders tiles and lists as status arrives: read them through wait_until (stale-safe).
        wait_until(
            lambda: "fps" in browser.find_element(By.CSS_SELECTOR, ".camera-tile .fig").text, what="tile fps"
        )
        wait_until(
            lambda: "not hardware-synchronised" in browser.find_element(By.ID, "sync").text, what="sync"
        )

        name = browser.find_element(By.ID, "take-name")
        name.clear()
        name.send_keys("browser take")
        button = browser.find_element(By.ID, "record")
        button.click()
        wait_until(lambda: button.get_attribute("data-recording") == "true", what="recording")
        wait_until(lambda: recording_frames(base) >= 20, what="20 frames recorded")
        button.click()
        wait_until(lambda: button.get_attribute("data-recording") == "false", what="stopped")

        def take_row() -> tuple[str, str, str, str] | None:
            items = browser.find_elements(By.CSS_SELECTOR, "#takes li")
            if not items:
                return None
            link = items[0].find_element(By.TAG_NAME, "a")
            return (
                items[0].get_attribute("data-state"),
                link.text,
                link.get_attribute("href"),
                items[0].get_attribute("data-take-id"),
            )

        _state, text, href, take_id = wait_until(
            lambda: (row := take_row()) is not None and row[0] == "finished" and row,
            what="finished take in the list",
        )
        assert text == "browser take"
        assert href.endswith(f"/api/v1/recordings/{take_id}/file")
