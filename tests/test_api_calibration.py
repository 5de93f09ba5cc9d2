"""Wand calibration through the REST API, as a studio tool drives it: capture a wave from the live (mock)
cameras, solve with progress, read the report, apply the rig live."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from appliance.compose import build_appliance
from tests.test_api import make_config
from web.app import create_app


def _poll(client: TestClient, pred: Any, timeout_s: float) -> dict[str, Any]:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        s: dict[str, Any] = client.get("/api/v1/calibration/status").json()
        if pred(s):
            return s
        time.sleep(0.1)
    raise AssertionError(f"calibration did not get there in {timeout_s} s: {s}")


def test_wand_capture_solve_report_and_apply_live(tmp_path: Path) -> None:
    config = make_config(
        tmp_path,
        scene="wand",
        cameras=[{"url": f"mock://paper/{i}"} for i in range(8)],
        capture={"fps_hz": 60.0, "workers": "threads"},
    )
    with TestClient(create_app(build_appliance(config)), base_url="http://127.0.0.1") as client:
        assert client.post("/api/v1/calibration/apply", json={}).status_code == 409  # nothing solved yet
        assert client.post("/api/v1/calibration/wand/start", json={}).json()["state"] == "capturing"
        _poll(client, lambda s: s["wand_frames"] >= 120, 60.0)
        captured = client.post("/api/v1/calibration/wand/stop", json={}).json()
        assert captured["state"] == "captured"
        assert set(captured["per_camera_wand_frames"]) == set("abcdefgh")

        assert (
            client.post("/api/v1/calibration/wand/solve", json={"use_initial_poses": True}).status_code == 200
        )
        done = _poll(client, lambda s: s["state"] in ("solved", "failed"), 180.0)
        assert done["state"] == "solved", done
        report = client.get("/api/v1/calibration/report").json()["report"]
        assert report["reprojection_rms_px"] < 0.5
        assert set(report["cameras"]) == set("abcdefgh")

        applied = client.post("/api/v1/calibration/apply", json={}).json()
        assert applied["applied"] is True and applied["summary"]["method"] == "wand"
        rig = json.loads(
            (tmp_path / "state" / "rig-applied.json").read_text()
        )  # the state folder, not the takes
        assert rig["format"] == "mvcap-rig" and len(rig["cameras"]) == 8
        assert not (tmp_path / "takes" / "rig-applied.json").exists()
        assert client.get("/api/v1/recordings").status_code == 200
        assert applied["rig_name"] == rig["name"]
        # Fusion goes on with the applied rig.
        before = client.get("/api/v1/status").json()["pipeline"]["fused"]
        end = time.monotonic() + 20
        while client.get("/api/v1/status").json()["pipeline"]["fused"] <= before + 10:
            assert time.monotonic() < end, "fusion stopped after the rig was applied"
            time.sleep(0.1)
