"""The operator's page in a real headless Chromium against a real `mvcap run` (capture-node processes, mock
cameras filming a wand wave with static reflections): the technician masks the reflections, runs the wand
calibration and applies it, records a take, replays it with the timeline and downloads its C3D; a wrong token
and an unreachable API say so. A take of a tracked drone replays with the body's axes drawn at the frame shown;
a camera's detection threshold and (on Aravis's fake camera, free-running) frame rate are set from the page, and
a mock camera's frame rate shows as the trigger's. Screenshots of each screen go to docs/img/."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests import test_browser
from tests.test_browser import CHROMEDRIVER, CHROMIUM, chromium_options, recording_frames
from tests.test_e2e import mvcap_run

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.e2e,
    pytest.mark.skipif(
        CHROMIUM is None or CHROMEDRIVER is None, reason="chromium / chromedriver not installed"
    ),
]

LOADED_S = 120.0
"""How long to wait for the live system: on a machine shared with other work, rates drop to a few Hz."""


def wait_until(pred: Any, timeout_s: float = LOADED_S, what: str = "condition") -> Any:
    return test_browser.wait_until(pred, max(timeout_s, LOADED_S), what)


IMG = Path(__file__).resolve().parents[1] / "docs" / "img"
CAMERAS = 4
REFLECTIONS = 3


def _config(tmp: Path, token: str | None = None) -> Path:
    lines = [
        "schema_version = 1",
        'rig = "paper"',
        'scene = "wand"',
        "[capture]",
        "fps_hz = 30.0",
        "[recording]",
        f'folder = "{tmp / "takes"}"',
        "min_free_mb = 1.0",
        "[server]",
        'host = "127.0.0.1"',
    ]
    if token:
        lines.append(f'token = "{token}"')
    for i in range(CAMERAS):
        lines += ["[[cameras]]", f'url = "mock://paper/{i}"', "[cameras.options]",
                  f"static_reflections = {REFLECTIONS}"]  # fmt: skip
    path = tmp / "mvcap.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def page(tmp_path: Path) -> Iterator[tuple[Any, Path]]:
    """Chromium with downloads going to tmp_path/downloads."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    downloads = tmp_path / "downloads"
    downloads.mkdir()
    opts = chromium_options(tmp_path / "chromium-profile", "1440,1000")
    opts.add_experimental_option(
        "prefs", {"download.default_directory": str(downloads), "download.prompt_for_download": False}
    )
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=opts)
    driver.execute_cdp_cmd("Page.setDownloadBehavior", {"behavior": "allow", "downloadPath": str(downloads)})
    driver.set_page_load_timeout(30)
    try:
        yield driver, downloads
    finally:
        driver.quit()


def _by_id(driver: Any, element_id: str) -> Any:
    from selenium.webdriver.common.by import By

    return driver.find_element(By.ID, element_id)


def _shot(driver: Any, name: str) -> None:
    IMG.mkdir(parents=True, exist_ok=True)
    driver.save_screenshot(str(IMG / name))


def _blobs_inside_masks(driver: Any) -> int:
    """Live blobs (as the page holds them) inside a masked disc of their camera: the page's own state."""
    return int(
        driver.execute_script(
            """
            let n = 0;
            rig.cameras.forEach((cam, i) => {
              const b = blobsByCamera.get(cam.id);
              if (!b) return;
              for (const [x, y] of b.xy) for (const [dx, dy, r] of masks[i] || [])
                if ((x - dx) ** 2 + (y - dy) ** 2 <= r * r) n += 1;
            });
            return n;"""
        )
    )


REPROJECTION_JS = """
let worst = 0, n = 0;
rig.cameras.forEach((cam) => {
  const b = blobsByCamera.get(cam.id);
  if (!b) return;
  for (const m of markers) {
    const uv = camProject(cam, m.p);
    if (!uv) continue;
    let best = Infinity;
    for (const [x, y] of b.xy) best = Math.min(best, Math.hypot(x - uv[0], y - uv[1]));
    if (best < 50) { worst = Math.max(worst, best); n += 1; }
  }
});
return [worst, n];"""
"""The worst distance (px) from a fused marker's reprojection to its nearest blob, and how many were compared."""


def _mask_reflections(driver: Any, base: str) -> None:
    from selenium.webdriver.common.by import By

    _by_id(driver, "tab-cameras").click()
    wait_until(
        lambda: len(driver.find_elements(By.CSS_SELECTOR, ".cam-view")) == CAMERAS, what="camera views"
    )
    wait_until(
        lambda: all(int(f.get_attribute("data-blobs")) > 0 for f in driver.find_elements(By.CSS_SELECTOR, ".cam-view")),
        what="blobs in every camera view",
    )  # fmt: skip
    _by_id(driver, "mask-frames").clear()
    _by_id(driver, "mask-frames").send_keys("45")
    _by_id(driver, "mask-learn").click()
    state = _by_id(driver, "mask-state")
    wait_until(lambda: state.get_attribute("data-state") == "done", 60, what="static reflections masked")
    wait_until(lambda: int(state.get_attribute("data-discs")) == CAMERAS * REFLECTIONS, what="discs shown")
    masks = httpx.get(f"{base}/api/v1/masks", timeout=5).json()
    assert [len(c["discs_px"]) for c in masks["cameras"]] == [REFLECTIONS] * CAMERAS
    # Detection in the capture nodes applies them: from now on no blob falls inside a disc.
    frames = int(_by_id(driver, "live").get_attribute("data-frames"))
    wait_until(lambda: int(_by_id(driver, "live").get_attribute("data-frames")) > frames + 10, what="frames")
    for _ in range(5):
        assert _blobs_inside_masks(driver) == 0
        frames = int(_by_id(driver, "live").get_attribute("data-frames"))
        wait_until(
            lambda f=frames: int(_by_id(driver, "live").get_attribute("data-frames")) > f, what="frame"
        )
    wait_until(lambda: all(f.get_attribute("data-discs") == str(REFLECTIONS)
                           for f in driver.find_elements(By.CSS_SELECTOR, ".cam-view")), what="discs drawn")  # fmt: skip
    _shot(driver, "operator-cameras.png")


def _edit_mask_and_settings(driver: Any, base: str) -> None:
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    view = driver.find_element(By.CSS_SELECTOR, '.cam-view[data-camera="1"]')
    view.send_keys(Keys.ENTER)  # the keyboard enlarges it
    detail = _by_id(driver, "camera-detail")
    wait_until(lambda: detail.is_displayed() and detail.get_attribute("data-camera") == "1", what="enlarged")
    canvas = _by_id(driver, "detail-view")
    ActionChains(driver).move_to_element_with_offset(canvas, -100, -60).click().perform()

    def discs() -> int:
        return len(httpx.get(f"{base}/api/v1/cameras/1/mask", timeout=5).json()["discs_px"])

    wait_until(lambda: discs() == REFLECTIONS + 1, what="a disc added by a click")
    ActionChains(driver).key_down(Keys.SHIFT).move_to_element_with_offset(canvas, -100, -60).click().key_up(
        Keys.SHIFT
    ).perform()
    wait_until(lambda: discs() == REFLECTIONS, what="the disc removed by a shift-click")

    exposure = _by_id(driver, "setting-exposure_us")
    exposure.clear()
    exposure.send_keys("800")
    exposure.send_keys(Keys.ENTER)  # submits the form
    msg = _by_id(driver, "settings-msg")
    wait_until(lambda: msg.get_attribute("data-ok") == "true", what="exposure applied")
    cam = httpx.get(f"{base}/api/v1/cameras/1", timeout=5).json()
    assert cam["settings"]["exposure_us"] == 800.0
    exposure.clear()
    exposure.send_keys("5000000")  # within the API's bounds (Aravis takes 10 s), beyond the mock camera's 1 s
    _by_id(driver, "settings-form").submit()
    wait_until(lambda: msg.get_attribute("data-ok") == "false", what="out-of-range refused")
    assert "exposure_us" in msg.text and "camera 1" in msg.text
    _shot(driver, "operator-camera-detail.png")
    _by_id(driver, "detail-close").click()


def _calibrate(driver: Any, base: str) -> None:
    from selenium.webdriver.common.by import By

    _by_id(driver, "tab-calibration").click()
    state = _by_id(driver, "cal-state")
    _by_id(driver, "cal-start").click()
    wait_until(lambda: state.get_attribute("data-state") == "capturing", what="capturing")
    wait_until(lambda: int(state.get_attribute("data-samples")) >= 150, 90, what="150 wand samples")
    wait_until(  # every camera's heat map shows where the wand went in its image
        lambda: len(figs := driver.find_elements(By.CSS_SELECTOR, ".coverage-cam")) == CAMERAS
        and all(int(f.get_attribute("data-samples")) > 0 and float(f.get_attribute("data-fraction")) > 0 for f in figs),
        what="coverage maps",
    )  # fmt: skip
    _shot(driver, "operator-calibration-coverage.png")
    _by_id(driver, "cal-stop").click()
    wait_until(lambda: state.get_attribute("data-state") == "captured", what="captured")
    _by_id(driver, "cal-solve").click()
    wait_until(lambda: state.get_attribute("data-state") in ("solved", "failed"), 240, what="solved")
    assert state.get_attribute("data-state") == "solved", state.text
    report = _by_id(driver, "cal-report")
    wait_until(lambda: report.get_attribute("data-status") in ("pass", "warn", "fail"), what="report")
    rows = report.find_elements(By.CSS_SELECTOR, "tr[data-camera]")
    assert len(rows) == CAMERAS
    assert report.find_elements(By.CSS_SELECTOR, "tr[data-pair]")
    _shot(driver, "operator-calibration-report.png")
    _by_id(driver, "cal-apply").click()
    wait_until(lambda: state.get_attribute("data-applied") == "true", what="applied")
    assert "applied" in state.text


def _record(driver: Any, base: str) -> str:
    from selenium.webdriver.common.by import By

    name = _by_id(driver, "take-name")
    name.clear()
    name.send_keys("wand take")
    button = _by_id(driver, "record")
    button.click()
    wait_until(lambda: button.get_attribute("data-recording") == "true", what="recording")
    wait_until(lambda: recording_frames(base) >= 60, 60, what="60 frames recorded")
    button.click()
    wait_until(lambda: button.get_attribute("data-recording") == "false", what="stopped")
    item = wait_until(
        lambda: (li := driver.find_elements(By.CSS_SELECTOR, "#takes li"))
        and li[0].get_attribute("data-state") == "finished" and li[0],
        what="the finished take",
    )  # fmt: skip
    return str(item.get_attribute("data-take-id"))


def _replay(driver: Any, take_id: str) -> None:
    from selenium.webdriver.common.keys import Keys

    _click_take_button(driver, take_id, ".//button[contains(., 'Replay')]")
    bar = _by_id(driver, "replay")
    wait_until(lambda: bar.is_displayed() and bar.get_attribute("data-take") == take_id, what="replay shown")
    assert _by_id(driver, "live").get_attribute("data-mode") == "replay"
    wait_until(lambda: int(bar.get_attribute("data-markers")) == 3, what="the wand's 3 markers replayed")
    _by_id(driver, "replay-play").click()  # pause
    scrub = _by_id(driver, "replay-scrub")
    scrub.send_keys(Keys.HOME)
    wait_until(lambda: bar.get_attribute("data-index") == "0", what="the first frame")
    first = int(bar.get_attribute("data-frame"))
    for _ in range(20):
        scrub.send_keys(Keys.ARROW_RIGHT)
    wait_until(lambda: bar.get_attribute("data-index") == "20", what="scrubbed 20 frames on")
    assert int(bar.get_attribute("data-frame")) > first
    trail_points = driver.execute_script(
        "let n = 0; for (const p of trails.values()) n += p.length; return n;"
    )
    assert trail_points > 3 * 10  # a second of trails behind each marker
    _shot(driver, "operator-replay.png")


def _click_take_button(driver: Any, take_id: str, selector: str) -> None:
    """Click one of the take's buttons (the list is redrawn every few seconds: find it afresh until it works)."""
    from selenium.webdriver.common.by import By

    def click() -> bool:
        item = driver.find_element(By.CSS_SELECTOR, f'#takes li[data-take-id="{take_id}"]')
        how = By.XPATH if selector.startswith(".//") else By.CSS_SELECTOR
        item.find_element(how, selector).click()
        return True

    wait_until(click, what=f"the take's {selector}")


def _download_c3d(driver: Any, take_id: str, downloads: Path) -> None:
    import ezc3d

    _click_take_button(driver, take_id, "button.export-c3d")
    path = downloads / f"{take_id}.c3d"
    wait_until(lambda: path.is_file() and path.stat().st_size > 0, 30, what="the C3D downloaded")
    c3d = ezc3d.c3d(str(path))
    assert c3d["header"]["points"]["last_frame"] - c3d["header"]["points"]["first_frame"] + 1 >= 60
    labels = c3d["parameters"]["POINT"]["LABELS"]["value"]
    assert len(labels) >= 3


def _rename_and_delete(driver: Any, base: str, take_id: str) -> None:

    _click_take_button(driver, take_id, ".//button[contains(., 'Rename')]")
    alert = wait_until(lambda: driver.switch_to.alert, what="the rename prompt")
    alert.send_keys("calibrated wand")
    alert.accept()
    wait_until(lambda: httpx.get(f"{base}/api/v1/recordings/{take_id}", timeout=5).json()["name"] == "calibrated wand",
               what="renamed")  # fmt: skip
    _click_take_button(driver, take_id, ".//button[contains(., 'Delete')]")
    wait_until(lambda: driver.switch_to.alert, what="the delete confirmation").accept()
    wait_until(
        lambda: httpx.get(f"{base}/api/v1/recordings/{take_id}", timeout=5).status_code == 404, what="deleted"
    )


def test_operator_masks_calibrates_records_replays_and_downloads(
    page: tuple[Any, Path], tmp_path: Path
) -> None:
    driver, downloads = page
    with mvcap_run(_config(tmp_path)) as (_proc, base):
        driver.get(base + "/")
        live = _by_id(driver, "live")
        wait_until(lambda: int(live.get_attribute("data-frames")) >= 20, 30, what="live frames")
        wait_until(lambda: int(live.get_attribute("data-markers")) >= 3, what="the wand's markers fused")
        wait_until(
            lambda: (
                driver.execute_script("let n = 0; for (const p of trails.values()) n += p.length; return n;")
                > 30
            ),
            what="trails behind the markers",
        )
        _shot(driver, "operator-live.png")

        _mask_reflections(driver, base)
        _edit_mask_and_settings(driver, base)
        _calibrate(driver, base)
        take_id = _record(driver, base)
        _replay(driver, take_id)
        _download_c3d(driver, take_id, downloads)
        _rename_and_delete(driver, base, take_id)
        assert not _by_id(driver, "api-banner").is_displayed()
        # Back to live: a marker reprojected by the applied rig lands on its blob in every camera that sees it
        # (the camera views draw both; checked in the page's own state).
        _by_id(driver, "replay-exit").click()
        assert _by_id(driver, "live").get_attribute("data-mode") == "live"
        _by_id(driver, "tab-cameras").click()  # the page asks for blobs only while the camera views show
        live = _by_id(driver, "live")
        since = int(live.get_attribute("data-frames"))
        wait_until(lambda: int(live.get_attribute("data-frames")) >= since + 2, what="live frames with blobs")
        worst_px, n = wait_until(
            lambda: (r := driver.execute_script(REPROJECTION_JS))[1] > 0 and r,
            what="live markers reprojected",
        )
        assert worst_px < 3.0 and not math.isnan(worst_px), (worst_px, n)


def test_wrong_token_and_unreachable_api_are_shown(page: tuple[Any, Path], tmp_path: Path) -> None:
    driver, _downloads = page
    with mvcap_run(_config(tmp_path, token="s3cret-token")) as (proc, base):
        driver.get(base + "/")
        wait_until(
            lambda: _by_id(driver, "state").text not in ("", "connecting…"),
            what="the page reading the status",
        )
        _by_id(driver, "token").send_keys("wrong")
        driver.execute_script("document.getElementById('token').dispatchEvent(new Event('change'))")
        banner = _by_id(driver, "api-banner")
        clicked = [0.0]

        def told_wrong() -> bool:
            if banner.is_displayed() and "token is wrong" in banner.text:
                return True
            if time.monotonic() - clicked[0] > 5.0:  # as an operator would: no answer yet, click again (a 401
                _by_id(driver, "record").click()  # starts no take, however often)
                clicked[0] = time.monotonic()
            return False

        wait_until(told_wrong, what="token message")
        _shot(driver, "operator-token-wrong.png")
        token = _by_id(driver, "token")
        token.clear()
        token.send_keys("s3cret-token")
        driver.execute_script("document.getElementById('token').dispatchEvent(new Event('change'))")
        _by_id(driver, "record").click()
        wait_until(
            lambda: _by_id(driver, "record").get_attribute("data-recording") == "true", what="recording"
        )
        _by_id(driver, "record").click()
        wait_until(
            lambda: _by_id(driver, "record").get_attribute("data-recording") == "false", what="stopped"
        )
        proc.kill()  # the appliance gone at once (its capture nodes follow when their pipe closes)
        proc.wait(20)
        wait_until(lambda: banner.is_displayed() and "API unreachable" in banner.text, what="unreachable")
        assert _by_id(driver, "state").text == "unreachable"


DRONE_CAMERAS = 4


def _drone_config(tmp: Path) -> Path:
    from mvcap.world.bodies import DRONE_MM

    lines = ["schema_version = 1", 'rig = "paper"', 'scene = "drone"', "[capture]", "fps_hz = 30.0",
             "[recording]", f'folder = "{tmp / "takes"}"', "min_free_mb = 1.0", "[server]", 'host = "127.0.0.1"',
             "[[rigid_bodies]]", 'name = "drone"', f"markers_mm = {DRONE_MM.tolist()}"]  # fmt: skip
    for i in range(DRONE_CAMERAS):
        lines += ["[[cameras]]", f'url = "mock://paper/{i}"']
    path = tmp / "mvcap.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


AXES_JS = """
const f = replay.frames[replay.index], cv = document.getElementById("view");
const drawn = window.mvcapPage.bodies.find((b) => b.name === "drone");
const pose = (f.bodies || []).find((b) => b.name === "drone");
if (!drawn || !pose) return null;
const o = project(pose.p, cv.width, cv.height), tip = rotate(pose.q, [AXIS_MM, 0, 0]);
const x = project([pose.p[0] + tip[0], pose.p[1] + tip[1], pose.p[2] + tip[2]], cv.width, cv.height);
// pixel evidence: the body's red x axis along the segment from 40 % to 95 % of its length
const ctx = cv.getContext("2d");
let red = 0;
for (let k = 40; k <= 95; k += 5) {
  const u = Math.round(o[0] + (x[0] - o[0]) * k / 100), v = Math.round(o[1] + (x[1] - o[1]) * k / 100);
  const d = ctx.getImageData(u - 1, v - 1, 3, 3).data;
  for (let j = 0; j < d.length; j += 4) if (d[j] > 200 && d[j + 1] < 140 && d[j + 2] < 140) { red += 1; break; }
}
return {drawn_frame: drawn.frame, frame: f.frame, origin_px: Math.hypot(drawn.origin[0] - o[0], drawn.origin[1] - o[1]),
        x_tip_px: Math.hypot(drawn.axes[0][0] - x[0], drawn.axes[0][1] - x[1]), red_samples: red, p: pose.p};"""
"""Where the page drew the drone's axes against where the shown replay frame's pose puts them, and red pixels on
the canvas along its x axis."""


def _axes_at(driver: Any, index: int) -> dict[str, Any]:
    from selenium.webdriver.common.keys import Keys

    bar, scrub = _by_id(driver, "replay"), _by_id(driver, "replay-scrub")
    scrub.send_keys(Keys.HOME)
    for _ in range(index):
        scrub.send_keys(Keys.ARROW_RIGHT)
    wait_until(lambda: bar.get_attribute("data-index") == str(index), what=f"replay frame {index}")

    def drawn_here() -> dict[str, Any] | None:  # the next display refresh draws the frame shown
        r: dict[str, Any] | None = driver.execute_script(AXES_JS)
        return r if r and r["drawn_frame"] == r["frame"] else None

    return dict(wait_until(drawn_here, 10, what=f"the drone's axes drawn at replay frame {index}"))


def test_a_take_of_a_drone_replays_with_its_axes_and_settings_are_set_from_the_page(
    page: tuple[Any, Path], tmp_path: Path
) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    driver, _downloads = page
    with mvcap_run(_drone_config(tmp_path)) as (_proc, base):
        driver.get(base + "/")
        live = _by_id(driver, "live")
        wait_until(lambda: int(live.get_attribute("data-bodies") or 0) >= 1, what="the drone tracked live")
        take_id = _record(driver, base)
        _click_take_button(driver, take_id, ".//button[contains(., 'Replay')]")
        bar = _by_id(driver, "replay")
        wait_until(lambda: bar.get_attribute("data-take") == take_id, what="replay shown")
        _by_id(driver, "replay-play").click()  # pause
        first, later = _axes_at(driver, 5), _axes_at(driver, 40)
        for at in (first, later):
            assert at["origin_px"] < 0.5 and at["x_tip_px"] < 0.5, at  # drawn at the shown frame's pose
            assert at["red_samples"] >= 8, at  # and on the canvas: the red x axis
        assert (
            math.dist(first["p"], later["p"]) > 20.0
        )  # the drone moved: a different pose, drawn where it is
        for _ in range(8):  # the keyboard zooms in on the drone for the screenshot
            _by_id(driver, "view").send_keys("+")
        draws = driver.execute_script("return window.mvcapPage.draws")
        wait_until(lambda: driver.execute_script("return window.mvcapPage.draws") > draws + 2, what="redrawn")
        _shot(driver, "operator-replay-rigid-body.png")
        _by_id(driver, "replay-exit").click()

        # The Cameras screen: camera 1's threshold from the keyboard, the mock's frame rate read-only (the trigger's).
        _by_id(driver, "tab-cameras").click()
        wait_until(
            lambda: len(driver.find_elements(By.CSS_SELECTOR, ".cam-view")) == DRONE_CAMERAS, what="views"
        )
        view = driver.find_element(By.CSS_SELECTOR, '.cam-view[data-camera="1"]')
        wait_until(lambda: int(view.get_attribute("data-blobs")) > 0, what="camera 1's blobs")
        # the grid may be re-rendered by the status poll: Enter on the view as it is now, until it takes it
        wait_until(
            lambda: (
                driver.find_element(By.CSS_SELECTOR, '.cam-view[data-camera="1"]').send_keys(Keys.ENTER)
                or True
            ),
            what="the camera's view taking Enter",
        )
        rate = wait_until(lambda: _by_id(driver, "setting-fps_hz"), what="the frame rate field")
        assert rate.get_attribute("readonly") is not None and rate.get_attribute("value") == "30"
        assert "read-only: set by the trigger" in _by_id(driver, "setting-fps_hz-hint").text
        threshold = _by_id(driver, "setting-threshold")
        assert threshold.get_attribute("value") == "60"
        threshold.clear()
        threshold.send_keys("250")  # above the mock markers' peak grey level: camera 1 finds no blob
        threshold.send_keys(Keys.ENTER)
        msg = _by_id(driver, "settings-msg")
        wait_until(lambda: msg.get_attribute("data-ok") == "true", what="threshold applied")
        assert httpx.get(f"{base}/api/v1/cameras/1", timeout=5).json()["settings"]["threshold"] == 250
        other = driver.find_element(By.CSS_SELECTOR, '.cam-view[data-camera="0"]')
        wait_until(lambda: view.get_attribute("data-blobs") == "0" and int(other.get_attribute("data-blobs")) > 0,
                   what="camera 1 blind, camera 0 not")  # fmt: skip
        _shot(driver, "operator-camera-settings.png")


@pytest.mark.aravis
def test_the_aravis_fake_cameras_frame_rate_is_set_from_the_page(
    page: tuple[Any, Path], tmp_path: Path
) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    from tests.test_camera_settings import _require_aravis

    _require_aravis()
    driver, _downloads = page
    config = _config(tmp_path).read_text().replace('scene = "wand"', 'scene = "walk"').split("[[cameras]]")[0]
    config += '[[cameras]]\nurl = "mock://paper/0"\n[[cameras]]\nurl = "aravis://Fake_1"\n'
    config += "[cameras.options]\nwidth = 64\nheight = 48\nfps = 40.0\n"
    (tmp_path / "mvcap.toml").write_text(config)
    with mvcap_run(tmp_path / "mvcap.toml") as (_proc, base):
        driver.get(base + "/")
        _by_id(driver, "tab-cameras").click()
        wait_until(lambda: driver.find_element(By.CSS_SELECTOR, '.cam-view[data-camera="1"]'), what="view")
        seen: list[dict[str, Any]] = []

        def streaming() -> (
            bool
        ):  # open and delivering frames; the measured rate on a loaded CI machine may lag
            cam = httpx.get(f"{base}/api/v1/cameras/1", timeout=5).json()
            seen[:] = [cam]
            return bool(cam["connected"]) and cam["frames"] > 20

        try:
            wait_until(streaming, what="the fake camera streaming")
        except AssertionError as err:
            raise AssertionError(f"{err}; last seen: {seen}") from err
        wait_until(  # the page's status poll brings the ranges as the open camera reports them
            lambda: (
                driver.execute_script("return cameras[1] && cameras[1].setting_ranges.fps_hz.max") == 1000
            ),
            what="the fake camera's own frame-rate range on the page",
        )
        # the grid may be re-rendered by the status poll: Enter on the view as it is now, until it takes it
        wait_until(
            lambda: (
                driver.find_element(By.CSS_SELECTOR, '.cam-view[data-camera="1"]').send_keys(Keys.ENTER)
                or True
            ),
            what="the camera's view taking Enter",
        )
        rate = wait_until(lambda: _by_id(driver, "setting-fps_hz"), what="the frame rate field")
        assert rate.get_attribute("readonly") is None
        assert "0.1 … 1000 Hz" in _by_id(driver, "setting-fps_hz-hint").text
        rate.clear()
        rate.send_keys("8")
        _by_id(driver, "settings-persist").send_keys(Keys.SPACE)  # keep after restart, from the keyboard
        rate.send_keys(Keys.ENTER)
        msg = _by_id(driver, "settings-msg")
        wait_until(lambda: msg.get_attribute("data-ok") == "true", what="frame rate applied")
        assert "(kept)" in msg.text
        wait_until(lambda: 5.0 < httpx.get(f"{base}/api/v1/cameras/1", timeout=5).json()["fps_hz"] < 11.0,
                   what="the fake camera at 8 Hz")  # fmt: skip
    saved = (tmp_path / "state" / "camera-settings.json").read_text()
    assert '"fps_hz": 8.0' in saved
