"""Per-camera detection threshold and frame rate as camera settings (issue 17 item 3), through the REST API.

The threshold is ours, so every camera takes it: set live, it changes that camera's blobs in the live stream
(and no other camera's), in the capture threads and in the capture-node processes alike; kept on request, it
comes back after a restart. The frame rate is settable where the driver lets it be (Aravis's own fake GenICam
camera, free-running); where the trigger sets it (mock and replay cameras on the rig's schedule, a triggered
Aravis camera) it is read-only and a PATCH says why."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from appliance.compose import build_appliance
from drivers.registry import open_camera
from tests.test_api import make_config
from tests.test_camera_settings import _require_aravis
from tests.waiting import wait_until
from web.app import create_app

BASE = "http://127.0.0.1"
HIGH = 250
"""A threshold above the mock markers' peak grey level (235): that camera finds no blob."""


def _camera(c: TestClient, i: int) -> dict[str, Any]:
    body: dict[str, Any] = c.get(f"/api/v1/cameras/{i}").json()
    return body


def _blobs_per_camera(c: TestClient, frames: int = 6) -> list[int]:
    """Blobs per camera index in the last of `frames` live messages."""
    ids = [cam["id"] for cam in c.get("/api/v1/rig").json()["rig"]["cameras"]][:2]
    with c.websocket_connect("ws://127.0.0.1/api/v1/live?blobs=true") as ws:
        msgs = [ws.receive_json() for _ in range(frames)]
    by_id = {b["camera"]: len(b["xy_px"]) for b in msgs[-1]["blobs"]}
    return [by_id.get(i, 0) for i in ids]


@pytest.fixture(params=["threads", pytest.param("process", marks=pytest.mark.slow)])
def client(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[TestClient]:
    config = make_config(tmp_path, capture={"workers": request.param})
    with TestClient(create_app(build_appliance(config)), base_url=BASE) as c:
        wait_until(lambda: all(_camera(c, i)["connected"] for i in (0, 1)), 60.0, "both cameras streaming")
        yield c


def test_threshold_is_a_live_per_camera_setting_applied_where_detection_runs(client: TestClient) -> None:
    cam = _camera(client, 1)
    assert cam["settings"]["threshold"] == 60  # [detection]'s until set
    assert cam["setting_ranges"]["threshold"] == {
        "min": 1.0, "max": 254.0, "unit": "grey levels", "min_exclusive": False, "read_only": None,
    }  # fmt: skip
    wait_until(lambda: min(_blobs_per_camera(client)) > 0, 30.0, "blobs in both cameras")
    r = client.patch("/api/v1/cameras/1", json={"threshold": HIGH})
    assert r.status_code == 200 and r.json()["settings"]["threshold"] == HIGH, r.text
    wait_until(lambda: (b := _blobs_per_camera(client))[1] == 0 and b[0] > 0, 30.0, "camera 1 alone blind")
    assert client.patch("/api/v1/cameras/1", json={"threshold": 60}).status_code == 200
    wait_until(lambda: _blobs_per_camera(client)[1] > 0, 30.0, "camera 1's blobs back")
    r = client.patch("/api/v1/cameras/1", json={"threshold": 255})
    assert r.status_code == 422 and "threshold" in r.text, r.text
    r = client.patch("/api/v1/cameras/1", json={"threshold": 80.5})
    assert r.status_code == 422 and "threshold" in r.text, r.text


def test_a_kept_threshold_comes_back_after_a_restart(tmp_path: Path) -> None:
    config = make_config(tmp_path)
    with TestClient(create_app(build_appliance(config)), base_url=BASE) as c:
        r = c.patch("/api/v1/cameras/0?persist=true", json={"threshold": HIGH})
        assert r.status_code == 200, r.text
    saved = json.loads((tmp_path / "state" / "camera-settings.json").read_text())
    assert saved["cameras"][0]["settings"] == {"threshold": HIGH}
    with TestClient(create_app(build_appliance(config)), base_url=BASE) as c:
        assert _camera(c, 0)["settings"]["threshold"] == HIGH and _camera(c, 1)["settings"]["threshold"] == 60
        wait_until(lambda: (b := _blobs_per_camera(c))[0] == 0 and b[1] > 0, 30.0, "camera 0 blind again")


def test_the_frame_rate_of_mock_and_replay_cameras_is_the_triggers(tmp_path: Path) -> None:
    config = make_config(tmp_path, cameras=[{"url": "mock://paper/0"}, {"url": "replay://mock/paper/1"}])
    with TestClient(create_app(build_appliance(config)), base_url=BASE) as c:
        wait_until(lambda: all(_camera(c, i)["connected"] for i in (0, 1)), 60.0, "both cameras streaming")
        for i in (0, 1):
            rate = _camera(c, i)["setting_ranges"]["fps_hz"]
            assert (rate["min"], rate["max"], rate["unit"]) == (30.0, 30.0, "Hz")
            assert (
                rate["read_only"].startswith("set by the trigger") and "[capture] fps_hz" in rate["read_only"]
            )
            r = c.patch(f"/api/v1/cameras/{i}", json={"fps_hz": 60.0})
            assert r.status_code == 422, r.text
            assert "fps_hz: read-only" in r.json()["detail"] and "set by the trigger" in r.json()["detail"]
            assert "fps_hz" not in _camera(c, i)["settings"]


@pytest.mark.aravis
def test_aravis_free_running_frame_rate_is_settable_and_triggered_is_read_only(tmp_path: Path) -> None:
    _require_aravis()
    cam = open_camera("aravis://Fake_1", {"width": 64, "height": 48, "buffer_count": 4})
    try:
        rate = cam.setting_ranges["fps_hz"]  # the fake camera's AcquisitionFrameRate node
        assert (rate.min, rate.max, rate.unit, rate.read_only) == (0.1, 1000.0, "Hz", None)
    finally:
        cam.close()
    cam = open_camera(
        "aravis://Fake_1", {"width": 64, "height": 48, "trigger_mode": "on", "trigger_source": "Software"}
    )
    try:
        why = cam.setting_ranges["fps_hz"].read_only
        assert why is not None and why.startswith("set by the trigger: TriggerMode on (Software)")
    finally:
        cam.close()

    config = make_config(
        tmp_path,
        cameras=[
            {"url": "mock://paper/0"},
            {"url": "aravis://Fake_1", "options": {"width": 64, "fps": 40.0}},
        ],
    )
    with TestClient(create_app(build_appliance(config)), base_url=BASE) as c:
        wait_until(lambda: _camera(c, 1)["fps_hz"] > 20.0, 30.0, "the Aravis fake camera streaming at 40 Hz")
        r = c.patch("/api/v1/cameras/1", json={"fps_hz": 5000.0})
        assert r.status_code == 422 and "0.1 to 1000 Hz" in r.json()["detail"], r.text
        r = c.patch("/api/v1/cameras/1?persist=true", json={"fps_hz": 8.0})
        assert r.status_code == 200 and r.json()["settings"]["fps_hz"] == 8.0, r.text
        wait_until(
            lambda: 5.0 < _camera(c, 1)["fps_hz"] < 11.0, 30.0, "the camera delivering 8 frames a second"
        )
    with TestClient(create_app(build_appliance(config)), base_url=BASE) as c:  # kept: 8 Hz again
        wait_until(lambda: 5.0 < _camera(c, 1)["fps_hz"] < 11.0, 30.0, "8 frames a second after the restart")
        assert _camera(c, 1)["settings"]["fps_hz"] == 8.0
