"""Camera settings the operator asks to keep (`PATCH /cameras/{id}?persist=true`, the page's "keep after restart")
are saved in the state folder and applied again at the next start, on Aravis's own fake GenICam camera; a
setting not asked to be kept is gone after a restart."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from appliance.compose import build_appliance
from tests.test_api import make_config
from tests.test_camera_settings import _require_aravis
from tests.waiting import wait_until
from web.app import create_app

BASE = "http://127.0.0.1"


def _camera(c: TestClient, i: int) -> dict[str, Any]:
    body: dict[str, Any] = c.get(f"/api/v1/cameras/{i}").json()
    return body


@pytest.mark.aravis
def test_kept_settings_come_back_after_a_restart_on_the_aravis_fake_camera(tmp_path: Path) -> None:
    _require_aravis()
    config = make_config(
        tmp_path, cameras=[{"url": "mock://paper/0"}, {"url": "aravis://Fake_1", "options": {"width": 64}}]
    )
    with TestClient(create_app(build_appliance(config)), base_url=BASE) as c:
        wait_until(lambda: _camera(c, 1)["connected"], 30.0, "the Aravis fake camera streaming")
        r = c.patch("/api/v1/cameras/1?persist=true", json={"gain_db": 4.0, "exposure_us": 2000.0})
        assert r.status_code == 200, r.text
        r = c.patch("/api/v1/cameras/0", json={"gain_db": 3.0})  # not kept
        assert r.status_code == 200, r.text
        r = c.patch("/api/v1/cameras/1?persist=true", json={"gain_db": 20.0})
        assert r.status_code == 422 and "0 to 10 dB" in r.json()["detail"]  # checked before anything is kept
    saved = json.loads((tmp_path / "state" / "camera-settings.json").read_text())
    assert saved["cameras"] == [
        {"camera": 1, "url": "aravis://Fake_1", "settings": {"gain_db": 4.0, "exposure_us": 2000.0}}
    ]
    with TestClient(create_app(build_appliance(config)), base_url=BASE) as c:
        wait_until(lambda: _camera(c, 1)["connected"], 30.0, "the Aravis fake camera streaming again")
        settings = _camera(c, 1)["settings"]
        assert settings["gain_db"] == pytest.approx(4.0) and settings["exposure_us"] == pytest.approx(2000.0)
        assert _camera(c, 0)["settings"].get("gain_db") != 3.0
