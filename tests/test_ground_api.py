"""Setting the floor with the L-frame over REST on a running appliance: the mock cameras film an L-frame lying
on the floor; the appliance records it, moves the rig so the floor is z = 0 with the corner at the origin, and
makes that rig live (GET /rig carries the ground summary)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient

from appliance.compose import build_appliance
from tests.test_api import make_config
from tests.waiting import wait_until
from web.app import create_app


def test_ground_from_the_lframe_puts_its_corner_at_the_origin_and_goes_live(tmp_path: Path) -> None:
    config = make_config(
        tmp_path,
        scene="lframe",
        cameras=[{"url": f"mock://paper/{i}"} for i in range(4)],
        capture={"fps_hz": 30.0, "workers": "threads"},
    )
    with TestClient(create_app(build_appliance(config)), base_url="http://127.0.0.1") as client:
        assert client.get("/api/v1/calibration/ground").json()["state"] == "idle"
        started = client.post("/api/v1/calibration/ground", json={"frames": 10})
        assert started.status_code == 200 and started.json()["state"] == "recording", started.text
        assert client.post("/api/v1/calibration/ground", json={}).status_code == 409
        wait_until(
            lambda: client.get("/api/v1/calibration/ground").json()["state"] in ("done", "failed"),
            60.0,
            "the floor set",
        )
        done = client.get("/api/v1/calibration/ground").json()
        assert done["state"] == "done", done
        pts = np.array(done["markers_mm"])
        assert len(pts) == 4 and done["fit_mm"] < 3.0
        corner = pts[np.argmin(np.linalg.norm(pts, axis=1))]
        assert np.allclose(corner, [0.0, 0.0, 8.0], atol=3.0)  # marker centres 8 mm above the floor
        assert np.allclose(pts[:, 2], 8.0, atol=3.0)
        rig = client.get("/api/v1/rig").json()
        assert rig["rig"]["meta"]["calibration"]["ground"]["lframe_fit_mm"] == done["fit_mm"]
        bad = client.post("/api/v1/calibration/ground", json={"frames": 1})
        assert bad.status_code == 422
