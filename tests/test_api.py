"""The REST API and the live WebSocket in-process (FastAPI TestClient) on real mock cameras, the real tracker and
real MCAP files in a temporary recordings folder. The real-subprocess checks are in test_e2e.py."""

from __future__ import annotations

import errno
import json
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from appliance.compose import build_appliance, default_writer_factory
from appliance.config import AppConfig, parse_config
from appliance.takes import Writer
from mvcap.errors import ConfigError
from mvcap.messages import Blobs2D, FusedFrame, LocalTracks, RigidBodyPose
from tests.waiting import wait_until
from web.app import create_app

TOKEN = "s3cret-token"


def make_config(tmp_path: Path, **extra: Any) -> AppConfig:
    data: dict[str, Any] = {
        "schema_version": 1,
        "rig": "paper",
        "scene": "walk",
        "cameras": [{"url": f"mock://paper/{i}"} for i in range(2)],
        # threads in-process start fast; the capture-node process is covered by test_capture and test_e2e
        "capture": {"fps_hz": 30.0, "workers": "threads"},
        "recording": {"folder": str(tmp_path / "takes"), "min_free_mb": 1.0},
    }
    for key, value in extra.items():
        data.setdefault(key, {}).update(value) if isinstance(value, dict) else data.update({key: value})
    return parse_config(data, "test")


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(build_appliance(make_config(tmp_path))), base_url="http://127.0.0.1") as c:
        yield c


def wait_for(pred: Any, timeout_s: float = 10.0) -> Any:
    return wait_until(pred, timeout_s, "condition")


def test_status_shows_state_rates_latency_trigger_and_each_camera(client: TestClient) -> None:
    wait_for(lambda: client.get("/api/v1/status").json()["pipeline"]["fused"] > 5)
    s = client.get("/api/v1/status").json()
    assert s["state"].startswith("capturing")
    assert s["trigger"]["synchronised"] is False
    assert "not hardware-synchronised" in s["trigger"]["reason"]
    assert s["latency_ms"]["exposure_to_fused"]["n"] > 0
    assert s["latency_ms"]["exposure_to_fused"]["p99_ms"] >= s["latency_ms"]["exposure_to_fused"]["p50_ms"]
    assert [c["url"] for c in s["cameras"]] == ["mock://paper/0", "mock://paper/1"]
    for cam in s["cameras"]:
        assert cam["connected"] is True
        assert {"fps_hz", "drops", "reconnects"} <= set(cam)
    assert client.get("/api/v1/health").json()["ok"] is True


def test_cameras_list_get_patch_and_jpeg(client: TestClient) -> None:
    cams = client.get("/api/v1/cameras").json()
    assert len(cams) == 2 and cams[1]["name"] == "b"
    assert client.get("/api/v1/cameras/1").json()["id"] == 1
    r = client.get("/api/v1/cameras/7")
    assert r.status_code == 404 and "no camera 7" in r.json()["detail"]
    r = client.patch("/api/v1/cameras/0", json={"exposure_us": 800.0})
    assert r.status_code == 200, r.text
    assert r.json()["settings"]["exposure_us"] == 800.0
    assert client.patch("/api/v1/cameras/0", json={"exposure_us": -1}).status_code == 422
    assert client.patch("/api/v1/cameras/0", json={"bogus": 1}).status_code == 422
    assert client.patch("/api/v1/cameras/0", json={}).status_code == 422  # the schema asks for one setting
    assert client.patch("/api/v1/cameras/0", json={"gain_db": False}).status_code == 422  # not 0 dB
    wait_for(lambda: client.get("/api/v1/cameras/0/image").status_code == 200)
    img = client.get("/api/v1/cameras/0/image")
    assert img.headers["content-type"] == "image/jpeg"
    assert img.content[:2] == b"\xff\xd8"


def test_live_websocket_sends_markers_with_timestamps_and_honours_decimation(client: TestClient) -> None:
    with client.websocket_connect("ws://127.0.0.1/api/v1/live?decimation=2&blobs=true") as ws:
        msgs = [json.loads(ws.receive_text()) for _ in range(6)]
        for _ in range(60):  # a loaded machine may need more frame sets before the walk is acquired
            if msgs[-1]["markers"]:
                break
            msgs.append(json.loads(ws.receive_text()))
    assert all(m["frame"] % 2 == 0 for m in msgs)
    frames = [m["frame"] for m in msgs]
    assert frames == sorted(frames)
    m = msgs[-1]
    assert m["markers"], "the walk scene is tracked"
    assert {"id", "label", "p", "v", "class"} <= set(m["markers"][0]) and len(m["markers"][0]["p"]) == 3
    ts = m["timestamps_ns"]
    assert ts["exposure"] <= ts["grab"] <= ts["detected"] <= ts["fused"] <= ts["sent"]
    # each camera that delivered to the set (a set emitted at its deadline on a loaded machine may miss one)
    assert len(m["blobs"]) == m["set"]["cameras"] and {b["camera"] for b in m["blobs"]} <= {0, 1}
    latest = client.get("/api/v1/markers/latest").json()
    assert latest["frame"] >= m["frame"] and "class" in latest["markers"][0]


def test_take_start_conflict_stop_list_download_export_delete(client: TestClient, tmp_path: Path) -> None:
    r = client.post("/api/v1/recordings", json={"name": "warm up #1"})
    assert r.status_code == 201, r.text
    take = r.json()
    take_id = take["id"]
    assert take["state"] == "recording" and take["name"] == "warm up #1"
    assert client.post("/api/v1/recordings", json={"name": "again"}).status_code == 409
    assert client.post("/api/v1/capture/stop", json={}).status_code == 409
    assert client.get("/api/v1/status").json()["state"].startswith("recording")
    wait_for(lambda: client.get(f"/api/v1/recordings/{take_id}").json()["frames"] >= 15)
    r = client.post(f"/api/v1/recordings/{take_id}/stop", json={})
    assert r.status_code == 200
    done = r.json()
    assert done["state"] == "finished" and done["frames"] >= 15 and done["duration_s"] > 0.3
    assert (
        client.post(f"/api/v1/recordings/{take_id}/stop", json={}).status_code == 200
    )  # stopping again is harmless
    listed = client.get("/api/v1/recordings").json()
    assert [t["id"] for t in listed] == [take_id]
    sidecar = json.loads((tmp_path / "takes" / f"{take_id}.json").read_text())
    assert sidecar["frames"] == done["frames"] and sidecar["rig"] == "paper"

    f = client.get(f"/api/v1/recordings/{take_id}/file")
    assert f.status_code == 200 and f.content[:5] == b"\x89MCAP"
    from appliance.recording import RecordingReader

    path = tmp_path / "dl.mcap"
    path.write_bytes(f.content)
    counts = RecordingReader(path).channel_counts()
    assert counts["/fusion/tracks"] == done["frames"]

    csv = client.post(f"/api/v1/recordings/{take_id}/export", json={"format": "csv"})
    assert csv.status_code == 200, csv.text
    assert len(csv.content.splitlines()) > 10
    assert client.post(f"/api/v1/recordings/{take_id}/export", json={"format": "xls"}).status_code == 422

    assert client.delete(f"/api/v1/recordings/{take_id}").status_code == 204
    assert client.get(f"/api/v1/recordings/{take_id}").status_code == 404
    assert client.get("/api/v1/recordings").json() == []


@pytest.mark.parametrize("bad", ["..", "..%2F..%2Fetc%2Fpasswd", "%2Fetc%2Fpasswd", "a.b", "x" * 200])
def test_download_cannot_reach_outside_the_recordings_folder(client: TestClient, bad: str) -> None:
    r = client.get(f"/api/v1/recordings/{bad}/file")
    assert r.status_code == 404
    assert "root:" not in r.text


def test_capture_stop_and_start(client: TestClient) -> None:
    r = client.post("/api/v1/capture/stop", json={})
    assert r.status_code == 200 and r.json()["running"] is False
    s = client.get("/api/v1/status").json()
    assert s["state"] == "idle" and not any(c["connected"] for c in s["cameras"])
    assert client.post("/api/v1/capture/start", json={}).json()["running"] is True
    wait_for(lambda: client.get("/api/v1/status").json()["fps_hz"] > 0)


def test_token_guards_mutations_and_is_redacted(tmp_path: Path) -> None:
    appliance = build_appliance(make_config(tmp_path, server={"token": TOKEN}, capture={"autostart": False}))
    with TestClient(create_app(appliance), base_url="http://127.0.0.1") as c:
        r = c.post("/api/v1/recordings", json={"name": "x"})
        assert r.status_code == 401 and "Bearer" in r.json()["detail"]
        assert (
            c.post("/api/v1/capture/start", json={}, headers={"Authorization": "Bearer wrong"}).status_code
            == 401
        )
        assert c.get("/api/v1/status").status_code == 200  # reading needs no token
        cfg = c.get("/api/v1/config").json()
        assert cfg["server"]["token"] == "***" and TOKEN not in json.dumps(cfg)
        ok = c.post("/api/v1/capture/start", json={}, headers={"Authorization": f"Bearer {TOKEN}"})
        assert ok.status_code == 200


def test_trigger_box_emulator_is_run_and_reported(tmp_path: Path) -> None:
    appliance = build_appliance(make_config(tmp_path, trigger={"url": "emulator"}))
    with TestClient(create_app(appliance), base_url="http://127.0.0.1") as c:
        wait_for(lambda: c.get("/api/v1/status").json()["trigger"].get("pulses", 0) > 10)
        trig = c.get("/api/v1/status").json()["trigger"]
        assert trig["kind"] == "serial" and trig["connected"] is True and trig["rate_hz"] == 30.0
        assert trig["synchronised"] is False and "emulator" in trig["reason"]


def test_take_refused_when_disk_has_too_little_space(tmp_path: Path) -> None:
    appliance = build_appliance(
        make_config(tmp_path, recording={"min_free_mb": 9e6}, capture={"autostart": False})
    )
    with TestClient(create_app(appliance), base_url="http://127.0.0.1") as c:
        r = c.post("/api/v1/recordings", json={"name": "big"})
        assert r.status_code == 507 and "free" in r.json()["detail"]


class FillingWriter:
    """A real RecordingWriter whose disk 'fills' after a few frame sets (ENOSPC from the OS, simulated)."""

    def __init__(self, inner: Writer, fail_after: int) -> None:
        self.inner = inner
        self.left = fail_after

    def write_frameset(self, stats: Mapping[str, Any], t_set_ns: int) -> None:
        self.left -= 1
        if self.left < 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.inner.write_frameset(stats, t_set_ns)

    def write_blobs(self, b: Blobs2D, t_set_ns: int) -> None:
        self.inner.write_blobs(b, t_set_ns)

    def write_local_tracks(self, t: LocalTracks, t_set_ns: int) -> None:
        self.inner.write_local_tracks(t, t_set_ns)

    def write_fused(self, f: FusedFrame, t_set_ns: int) -> None:
        self.inner.write_fused(f, t_set_ns)

    def write_body(self, pose: RigidBodyPose, t_set_ns: int) -> None:
        self.inner.write_body(pose, t_set_ns)

    def close(self) -> None:
        self.inner.close()


def test_disk_filling_up_stops_the_take_cleanly_and_status_says_so(tmp_path: Path) -> None:
    appliance = build_appliance(
        make_config(tmp_path),
        writer_factory=lambda path, meta, setup: FillingWriter(default_writer_factory(path, meta, setup), 10),
    )
    with TestClient(create_app(appliance), base_url="http://127.0.0.1") as c:
        take_id = c.post("/api/v1/recordings", json={"name": "fills"}).json()["id"]
        wait_for(lambda: not c.get("/api/v1/status").json()["recording"]["active"])
        s = c.get("/api/v1/status").json()
        assert "disk full" in s["recording"]["last_event"]
        assert s["state"].startswith("capturing")  # live view goes on
        t = c.get(f"/api/v1/recordings/{take_id}").json()
        assert t["state"] == "stopped: disk full" and t["frames"] == 10
        from appliance.recording import RecordingReader

        assert (
            RecordingReader(tmp_path / "takes" / f"{take_id}.mcap").channel_counts()["/fusion/tracks"] == 10
        )


def test_an_injected_camera_opener_never_changes_the_capture_architecture(tmp_path: Path) -> None:
    from drivers.registry import open_camera

    opened: list[str] = []

    def opener(url: str, options: Any = None, context: Any = None) -> Any:
        opened.append(url)
        return open_camera(url, options, context)

    with pytest.raises(ConfigError, match=r"capture\.workers"):
        build_appliance(make_config(tmp_path, capture={"workers": "process"}), opener=opener)
    appliance = build_appliance(make_config(tmp_path), opener=opener)
    with TestClient(create_app(appliance), base_url="http://127.0.0.1") as c:
        wait_for(lambda: c.get("/api/v1/status").json()["pipeline"]["fused"] > 2)
        assert c.get("/api/v1/capture").json()["workers"] == "threads"
    assert opened == ["mock://paper/0", "mock://paper/1"]


def test_config_is_the_typed_running_config(client: TestClient) -> None:
    cfg = client.get("/api/v1/config").json()
    assert cfg["schema_version"] == 1 and cfg["capture"]["workers"] == "threads"
    assert [c["url"] for c in cfg["cameras"]] == ["mock://paper/0", "mock://paper/1"]
    assert cfg["server"]["token"] is None
    schema = client.get("/openapi.json").json()
    ok = schema["paths"]["/api/v1/config"]["get"]["responses"]["200"]["content"]["application/json"]
    assert ok["schema"]["$ref"].endswith("/ConfigOut")


def test_every_openapi_model_and_field_is_described(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    missing = []
    for name, schema in spec["components"]["schemas"].items():
        if name in ("HTTPValidationError", "ValidationError") or name.startswith("ValidationError"):
            continue
        if not schema.get("description"):
            missing.append(name)
        for field, prop in schema.get("properties", {}).items():
            if not prop.get("description"):
                missing.append(f"{name}.{field}")
    assert missing == []
    assert "/api/v1/recordings/{take_id}/file" in spec["paths"]


def test_page_is_served_at_root(client: TestClient) -> None:
    r = client.get("/")
    assert r.status_code == 200 and "mvcap" in r.text and "app.js" in r.text
    assert client.get("/app.js").status_code == 200
