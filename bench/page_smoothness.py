"""Whether the operator page stays smooth at 240 fps input: the 3D view's draw rate and what the page costs.

Owns `measure(...)`: a real `mvcap run` (`bench.harness.MvcapRun`) with 8 replay cameras at 240 fps (frames
held in memory, so the run measures the pipeline and the page, not the mock renderer; `bench.live.config_toml`),
its process tree's CPU (/proc, the capture nodes included) and fused rate over a window without the page, then the
page open in Debian's headless Chromium (selenium) on the 3D view (or `--screen cameras`) for the same window.
Reported:

- the page's requestAnimationFrame draw interval p50 / p99 (`window.mvcapPage.drawTimes`, web/static/app.js:
  `draw()` runs once per display refresh, from the latest message only, never once per message);
- the share of the WebSocket messages the page received: messages taken in / fused frames published in the
  window ÷ the page's `decimation=2` (1.0 = it missed none it was sent);
- the page main thread's busy share: Chromium's own `TaskDuration` (CDP `Performance.getMetrics`) and the
  page's self-timing (drawing, and parsing + taking in messages) per wall second; long tasks (> 50 ms,
  `PerformanceObserver('longtask')`) counted;
- what the page costs the server: its fused rate and the tree's CPU with the page open against without, in % of
  a core and in CPU ms per fused frame set (the live WebSocket, with every camera's blobs only on the Cameras
  screen; `/status` once a second; the takes list every 3 s). On a loaded machine the fused rate and so the CPU
  fall with the page open: read the fused rates beside the CPU.

Headless Chromium draws at its own 60 Hz frame clock. An operator's browser normally runs on another machine: here
it shares the cores, so it runs at nice 19 (`--browser-same-priority` to leave it), and its own CPU is reported.
NOT here: the thumbnails' cost (`bench.page_thumbnails`), the live latency (`bench.live`).

    .venv/bin/python -m bench.page_smoothness [--cameras 8] [--fps 240] [--seconds 10] [--screen 3d|cameras]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.harness import MvcapRun
from bench.live import config_toml
from bench.page_thumbnails import _tree_cpu_s

DECIMATION = 2
"""The page's `/live?decimation=2` (web/static/app.js `connectLive`)."""

_STATS_JS = """
const s = window.mvcapPage;
return s ? {draws: s.draws, times: Array.from(s.drawTimes), drawBusyMs: s.drawBusyMs, messages: s.messages,
            messageBusyMs: s.messageBusyMs, now: performance.now(), longtasks: window.benchLongtasks || [0, 0]}
         : null;"""
_LONGTASKS_JS = """
window.benchLongtasks = [0, 0];
try {
  new PerformanceObserver((list) => {
    for (const e of list.getEntries()) { window.benchLongtasks[0] += 1; window.benchLongtasks[1] += e.duration; }
  }).observe({type: "longtask"});
} catch (err) { window.benchLongtasks = [-1, -1]; }"""


class PageBenchError(RuntimeError):
    """The page could not be measured (no Chromium, or it never drew)."""


def _chromium(profile: Path) -> Any:
    """Debian's Chromium, headless, nothing reaching out to the network (as the browser tests start it)."""
    from selenium import webdriver
    from selenium.common.exceptions import WebDriverException
    from selenium.webdriver.chrome.service import Service

    binary = shutil.which("chromium") or shutil.which("chromium-browser")
    driver_path = shutil.which("chromedriver")
    if binary is None or driver_path is None:
        raise PageBenchError("chromium and chromedriver are needed (apt install chromium chromium-driver)")
    opts = webdriver.ChromeOptions()
    opts.binary_location = binary
    for flag in (
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        f"--user-data-dir={profile}", "--window-size=1440,1000",
    ):  # fmt: skip
        opts.add_argument(flag)
    try:
        driver = webdriver.Chrome(service=Service(driver_path), options=opts)
    except WebDriverException as err:
        raise PageBenchError(f"cannot start {binary} through {driver_path}: {err.msg}") from err
    driver.set_page_load_timeout(60)
    return driver


def _wait(pred: Any, timeout_s: float, what: str) -> Any:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(0.2)
    raise PageBenchError(f"{what}: not within {timeout_s:g} s")


def _tree_pids(pid: int) -> list[int]:
    """`pid` and its descendants (chromedriver, Chromium and its renderer processes)."""
    from bench.live import child_pids

    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += child_pids(p)
    return out


def _lowest_priority(pid: int) -> None:
    """The browser tree at nice 19: an operator's browser normally runs on another machine, so on this one it
    takes only the CPU the appliance leaves (its own figures then show what a slow machine gives the page)."""
    for p in _tree_pids(pid):
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, p, 19)


def _task_s(driver: Any) -> float:
    metrics = driver.execute_cdp_cmd("Performance.getMetrics", {})["metrics"]
    return float(next(m["value"] for m in metrics if m["name"] == "TaskDuration"))


def _draw_intervals_ms(a: dict[str, Any], b: dict[str, Any]) -> np.ndarray:
    """The draw intervals between two snapshots of the page's ring of draw times."""
    ring = len(b["times"])
    n = min(b["draws"] - a["draws"], ring - 1)
    idx = [(b["draws"] - n + k) % ring for k in range(n)]
    return np.diff(np.asarray([b["times"][i] for i in idx], dtype=np.float64))


def measure(
    cameras: int = 8,
    fps_hz: float = 240.0,
    window_s: float = 10.0,
    warmup_s: float = 3.0,
    low_priority_browser: bool = True,
    screen: str = "3d",
) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="mvcap-bench-page-") as tmp:
        folder = Path(tmp)
        config = folder / "mvcap.toml"
        config.write_text(config_toml(fps_hz, folder / "takes", cameras, "replay", "paper"))
        with MvcapRun(config, folder / "run.log", port=0) as run:
            _wait(lambda: run.status()["fps_hz"] > 0.5 * fps_hz, 90.0, "the appliance fusing")
            time.sleep(warmup_s)
            c0, t0, pub = _tree_cpu_s(run.pid), time.monotonic(), run.status()["live"]["published"]
            time.sleep(window_s)
            quiet = (_tree_cpu_s(run.pid) - c0) / (time.monotonic() - t0)
            fused_quiet = (run.status()["live"]["published"] - pub) / (time.monotonic() - t0)
            driver = _chromium(folder / "chromium-profile")
            try:
                driver.execute_cdp_cmd("Performance.enable", {})
                driver.get(run.url + "/")
                if low_priority_browser:
                    _lowest_priority(driver.service.process.pid)
                if screen == "cameras":  # the camera views: every camera's blobs in the stream, thumbnails
                    driver.execute_script('document.getElementById("tab-cameras").click()')
                driver.execute_script(_LONGTASKS_JS)
                _wait(
                    lambda: (driver.execute_script(_STATS_JS) or {}).get("messages", 0) > 50, 60.0, "messages"
                )
                time.sleep(warmup_s)
                a, task0, pub0 = (
                    driver.execute_script(_STATS_JS),
                    _task_s(driver),
                    run.status()["live"]["published"],
                )
                browser = driver.service.process.pid  # chromedriver, and Chromium under it
                c1, t1, cb1 = _tree_cpu_s(run.pid), time.monotonic(), _tree_cpu_s(browser)
                time.sleep(window_s)
                b, task1, st = driver.execute_script(_STATS_JS), _task_s(driver), run.status()
                with_page = (_tree_cpu_s(run.pid) - c1) / (time.monotonic() - t1)
                browser_cores = (_tree_cpu_s(browser) - cb1) / (time.monotonic() - t1)
            finally:
                driver.quit()
    wall_ms = b["now"] - a["now"]
    intervals = _draw_intervals_ms(a, b)
    if intervals.size < 10:
        raise PageBenchError(f"the page drew {intervals.size + 1} times in {wall_ms / 1e3:.1f} s")
    published = st["live"]["published"] - pub0
    received = b["messages"] - a["messages"]
    p50, p99 = np.percentile(intervals, [50, 99])
    return {
        "cameras": cameras,
        "fps_hz": fps_hz,
        "screen": screen,
        "window_s": round(wall_ms / 1e3, 2),
        "fused_per_s_without_page": round(fused_quiet, 1),
        "fused_per_s": round(published / (wall_ms / 1e3), 1),
        "draws_per_s": round(intervals.size / (intervals.sum() / 1e3), 1),
        "draw_interval_p50_ms": round(float(p50), 2),
        "draw_interval_p99_ms": round(float(p99), 2),
        "messages_per_s": round(received / (wall_ms / 1e3), 1),
        "message_share": round(received / max(published / DECIMATION, 1.0), 3),
        "main_thread_busy_share": round((task1 - task0) * 1e3 / wall_ms, 3),
        "page_self_busy_share": round(
            (b["drawBusyMs"] - a["drawBusyMs"] + b["messageBusyMs"] - a["messageBusyMs"]) / wall_ms, 3
        ),
        "draw_ms_mean": round((b["drawBusyMs"] - a["drawBusyMs"]) / max(b["draws"] - a["draws"], 1), 3),
        "message_ms_mean": round((b["messageBusyMs"] - a["messageBusyMs"]) / max(received, 1), 3),
        "longtasks": int(b["longtasks"][0] - a["longtasks"][0]),
        "longtask_ms": round(float(b["longtasks"][1] - a["longtasks"][1]), 1),
        "server_cpu_cores_without_page": round(quiet, 3),
        "server_cpu_cores_with_page": round(with_page, 3),
        "server_cpu_added_percent_of_a_core": round(100 * (with_page - quiet), 1),
        "server_cpu_ms_per_fused_without_page": round(1e3 * quiet / max(fused_quiet, 1e-9), 3),
        "server_cpu_ms_per_fused_with_page": round(
            1e3 * with_page / max(published / (wall_ms / 1e3), 1e-9), 3
        ),
        "browser_nice_19": low_priority_browser,
        "chromium_cpu_cores": round(browser_cores, 3),
        "load_average": round(os.getloadavg()[0], 1),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cameras", type=int, default=8)
    p.add_argument("--fps", type=float, default=240.0)
    p.add_argument("--seconds", type=float, default=10.0, help="each window: without, then with the page")
    p.add_argument(
        "--browser-same-priority",
        action="store_true",
        help="leave Chromium at normal priority (default: nice 19)",
    )
    p.add_argument(
        "--screen", choices=("3d", "cameras"), default="3d", help="the page's screen while measured"
    )
    args = p.parse_args()
    low = not args.browser_same_priority
    print(json.dumps(measure(args.cameras, args.fps, args.seconds, 3.0, low, args.screen), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
