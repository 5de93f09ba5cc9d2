"""Camera settings are checked against the camera's own ranges, in one place, whether capture runs or not; a
setting the device refuses is rolled back and the camera keeps streaming (issue 11, defect 3).

Through the REST API (FastAPI TestClient) on real mock cameras, a mock camera that refuses part-way, and
Aravis's own fake GenICam camera (MVCAP_REQUIRE_ARAVIS=1 makes its tests fail instead of skipping)."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from appliance.compose import build_appliance
from drivers.base import CameraDevice, CameraInfo, CaptureContext, SettingRange
from drivers.registry import open_camera
from mvcap.errors import DeviceNotFoundError, DriverError
from mvcap.messages import Frame
from tests.test_api import make_config
from tests.waiting import wait_until
from web.app import create_app

BASE = "http://127.0.0.1"


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(build_appliance(make_config(tmp_path))), base_url=BASE) as c:
        yield c


def _camera(c: TestClient, i: int) -> dict[str, Any]:
    r = c.get(f"/api/v1/cameras/{i}")
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def test_cameras_report_their_ranges_and_the_schema_carries_every_backends_bounds(client: TestClient) -> None:
    ranges = client.get("/api/v1/cameras").json()[0]["setting_ranges"]
    gain = {"min": -12.0, "max": 24.0, "unit": "dB", "min_exclusive": False, "read_only": None}
    assert ranges["gain_db"] == gain
    assert ranges["exposure_us"]["max"] == 1e6 and ranges["exposure_us"]["min_exclusive"] is True
    schema = client.get("/openapi.json").json()["components"]["schemas"]["CameraSettingsIn"]["properties"]
    assert schema["gain_db"]["maximum"] >= 48.0 and schema["gain_db"]["minimum"] <= -12.0  # mock and Aravis
    assert schema["exposure_us"]["maximum"] >= 1e7  # Aravis allows 10 s


def test_out_of_range_is_422_naming_the_field_and_the_range_while_running(client: TestClient) -> None:
    wait_until(lambda: _camera(client, 0)["connected"], 20.0, "camera 0 streaming")
    r = client.patch("/api/v1/cameras/0", json={"gain_db": 48.0})
    assert r.status_code == 422, r.text
    assert "gain_db" in r.json()["detail"] and "-12 to 24 dB" in r.json()["detail"]
    camera = _camera(client, 0)
    assert "gain_db" not in camera["settings"] and camera["connected"]


def test_out_of_range_is_422_while_stopped_and_a_valid_value_configures_on_start(client: TestClient) -> None:
    assert client.post("/api/v1/capture/stop", json={}).json()["running"] is False
    r = client.patch("/api/v1/cameras/1", json={"gain_db": 30.0})
    assert r.status_code == 422 and "-12 to 24 dB" in r.json()["detail"], r.text
    assert "gain_db" not in _camera(client, 1)["settings"]  # nothing stored
    r = client.patch("/api/v1/cameras/1", json={"gain_db": 6.0})
    assert r.status_code == 200 and r.json()["settings"]["gain_db"] == 6.0, r.text
    assert client.post("/api/v1/capture/start", json={}).json()["running"] is True
    camera = wait_until(lambda: (c := _camera(client, 1))["connected"] and c, 20.0, "camera 1 configured")
    assert camera["settings"]["gain_db"] == 6.0 and camera["last_error"] is None


@pytest.mark.parametrize("value", [False, True, "6", [6]])
def test_a_setting_that_is_not_a_number_is_422(client: TestClient, value: object) -> None:
    r = client.patch("/api/v1/cameras/0", json={"gain_db": value})
    assert r.status_code == 422, r.text
    assert "gain_db" not in _camera(client, 0)["settings"]


class RefusingCamera:
    """A real mock camera whose device takes the exposure, then refuses a gain above 12 dB (part-way, as a
    GenICam camera refusing its second register write does), although it reports the mock's range."""

    def __init__(self, inner: CameraDevice) -> None:
        self.inner = inner

    @property
    def info(self) -> CameraInfo:
        return self.inner.info

    @property
    def setting_ranges(self) -> Mapping[str, SettingRange]:
        return self.inner.setting_ranges

    def grab(self, timeout_s: float = 1.0) -> Frame:
        return self.inner.grab(timeout_s)

    def apply_settings(self, settings: dict[str, Any]) -> dict[str, Any]:
        if float(settings.get("gain_db", 0.0)) > 12.0:
            if "exposure_us" in settings:
                self.inner.apply_settings({"exposure_us": settings["exposure_us"]})
            raise DriverError(self.info.url, "Gain register write refused")
        return self.inner.apply_settings(settings)

    def close(self) -> None:
        self.inner.close()


def test_a_setting_the_device_refuses_is_rolled_back_and_the_camera_keeps_streaming(tmp_path: Path) -> None:
    devices: list[RefusingCamera] = []

    def opener(
        url: str, options: Mapping[str, Any] | None = None, context: CaptureContext | None = None
    ) -> CameraDevice:
        cam = RefusingCamera(open_camera(url, options, context))
        devices.append(cam)
        return cam

    appliance = build_appliance(make_config(tmp_path), opener=opener)
    with TestClient(create_app(appliance), base_url=BASE) as c:
        wait_until(lambda: _camera(c, 0)["connected"], 20.0, "camera 0 streaming")
        assert c.patch("/api/v1/cameras/0", json={"exposure_us": 900.0}).status_code == 200
        frames = _camera(c, 0)["frames"]
        # the mock renders its first frame at a new brightness slowly (it draws its marker stamps once per level)
        wait_until(lambda: _camera(c, 0)["frames"] > frames + 3, 20.0, "camera 0 streaming at 900 µs")
        frames = _camera(c, 0)["frames"]
        r = c.patch("/api/v1/cameras/0", json={"exposure_us": 400.0, "gain_db": 18.0})
        assert r.status_code == 503, r.text
        assert "restored" in r.json()["detail"] and "Gain register" in r.json()["detail"]
        camera = _camera(c, 0)
        assert camera["settings"]["exposure_us"] == 900.0 and "gain_db" not in camera["settings"]
        device = next(d for d in devices if d.info.url.endswith("/0"))
        assert device.info.settings["exposure_us"] == 900.0  # the device itself was put back
        wait_until(lambda: _camera(c, 0)["frames"] > frames + 10, 10.0, "camera 0 streaming on")
        camera = _camera(c, 0)
        assert camera["connected"] and camera["reconnects"] == 0


class StallingCamera(RefusingCamera):
    """A real mock camera whose next grab, once `stall` is set, blocks for 4 s (a loaded machine, a slow
    first frame at a new brightness): longer than a settings request waits."""

    def __init__(self, inner: CameraDevice) -> None:
        super().__init__(inner)
        self.stall = threading.Event()
        self.stalling = threading.Event()

    def grab(self, timeout_s: float = 1.0) -> Frame:
        if self.stall.is_set():
            self.stall.clear()
            self.stalling.set()
            time.sleep(4.0)
        return self.inner.grab(timeout_s)

    def apply_settings(self, settings: dict[str, Any]) -> dict[str, Any]:
        return self.inner.apply_settings(settings)


def test_a_setting_the_camera_thread_is_too_slow_to_apply_is_409_and_never_applied_later(
    tmp_path: Path,
) -> None:
    # found by R11 on a loaded machine: the request timed out (503 "refused ... restored"), then applied anyway
    devices: list[StallingCamera] = []

    def opener(
        url: str, options: Mapping[str, Any] | None = None, context: CaptureContext | None = None
    ) -> CameraDevice:
        cam = StallingCamera(open_camera(url, options, context))
        devices.append(cam)
        return cam

    appliance = build_appliance(make_config(tmp_path), opener=opener)
    with TestClient(create_app(appliance), base_url=BASE) as c:
        wait_until(lambda: _camera(c, 0)["connected"], 20.0, "camera 0 streaming")
        device = next(d for d in devices if d.info.url.endswith("/0"))
        before = dict(device.info.settings)
        device.stall.set()
        assert device.stalling.wait(20.0), "the capture thread never grabbed again"
        r = c.patch("/api/v1/cameras/0", json={"gain_db": 6.0})
        assert r.status_code == 409, r.text
        frames = _camera(c, 0)["frames"]
        wait_until(lambda: _camera(c, 0)["frames"] > frames + 5, 20.0, "camera 0 streaming after the stall")
        assert "gain_db" not in _camera(c, 0)["settings"]
        assert device.info.settings.get("gain_db") == before.get("gain_db")  # the device never got it
        assert c.patch("/api/v1/cameras/0", json={"gain_db": 6.0}).status_code == 200


# -- Aravis's fake GenICam camera --------------------------------------------------------------------------
def _require_aravis() -> None:
    try:
        from drivers.aravis import load_aravis

        load_aravis()
    except DeviceNotFoundError as err:
        if os.environ.get("MVCAP_REQUIRE_ARAVIS"):
            raise
        pytest.skip(f"Aravis not importable: {err}")


@pytest.mark.aravis
def test_aravis_fake_camera_reports_its_own_exposure_and_gain_ranges(tmp_path: Path) -> None:
    _require_aravis()
    cam = open_camera("aravis://Fake_1", {"width": 64, "height": 48, "buffer_count": 4})
    try:
        ranges = cam.setting_ranges
        assert ranges["gain_db"] == SettingRange(0.0, 10.0, "dB")  # the fake camera's Gain node, not 48 dB
        assert ranges["exposure_us"] == SettingRange(10.0, 10_000_000.0, "µs")
    finally:
        cam.close()

    config = make_config(
        tmp_path, cameras=[{"url": "mock://paper/0"}, {"url": "aravis://Fake_1", "options": {"width": 64}}]
    )
    with TestClient(create_app(build_appliance(config)), base_url=BASE) as c:
        wait_until(lambda: _camera(c, 1)["connected"], 30.0, "the Aravis fake camera streaming")
        assert _camera(c, 1)["setting_ranges"]["gain_db"]["max"] == 10.0
        r = c.patch("/api/v1/cameras/1", json={"gain_db": 20.0})
        assert r.status_code == 422 and "0 to 10 dB" in r.json()["detail"], r.text
        r = c.patch("/api/v1/cameras/1", json={"exposure_us": 5.0})
        assert r.status_code == 422 and "10 to 1e+07 µs" in r.json()["detail"], r.text
        r = c.patch("/api/v1/cameras/1", json={"gain_db": 4.0, "exposure_us": 2000.0})
        assert r.status_code == 200, r.text
        assert r.json()["settings"]["gain_db"] == 4.0 and _camera(c, 1)["connected"]
