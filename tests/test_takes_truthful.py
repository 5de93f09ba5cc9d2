"""Takes never lie (issue 11, defect 4): the recordings folder holds only takes, and however a take ends (a full
disk, a write error, shutdown, a camera lost on the way) its sidecar says what happened, `stop` answers its final
state, and a take that cannot record is refused instead of handing out an id that 404s.

In-process (FastAPI TestClient, real mock cameras, real MCAP files) with injected failing writers and a disk
that fills for new blocks only, and a real `mvcap run` filling a real 4 MB tmpfs (skipped where mounting is not
allowed)."""

from __future__ import annotations

import errno
import json
import os
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from appliance import take_service, takes
from appliance.compose import applied_rig_path, build_appliance, default_writer_factory
from appliance.config import parse_config
from appliance.recording import RecordingReader, recover
from drivers.base import CameraDevice, CameraInfo, CaptureContext, SettingRange
from drivers.registry import open_camera
from mvcap.errors import ConfigError, DeviceNotFoundError, DriverError
from mvcap.messages import Frame
from tests.faultkit import small_tmpfs
from tests.test_api import FillingWriter, make_config
from tests.waiting import wait_until
from web.app import create_app

BASE = "http://127.0.0.1"


def _sidecar(folder: Path, take_id: str) -> dict[str, Any]:
    meta: dict[str, Any] = json.loads((folder / f"{take_id}.json").read_text())
    return meta


def _ended(c: TestClient, take_id: str) -> dict[str, Any]:
    def done() -> dict[str, Any]:
        t: dict[str, Any] = c.get(f"/api/v1/recordings/{take_id}").json()
        return t if t["state"] != "recording" and t["finalised"] is not None else {}  # ended, and closed

    return wait_until(done, 30.0, f"take {take_id} ending")


# -- the recordings folder holds takes only ------------------------------------------------------------------
def test_other_json_files_are_not_takes_and_cannot_be_read_or_deleted_as_takes(tmp_path: Path) -> None:
    folder = tmp_path / "takes"
    folder.mkdir()
    rig = folder / "rig-applied.json"
    rig.write_text(json.dumps({"format": "mvcap-rig", "name": "paper", "cameras": []}))
    (folder / "notes.json").write_text(json.dumps({"id": "notes"}))  # names itself, but has no state
    appliance = build_appliance(make_config(tmp_path, capture={"autostart": False}))
    with TestClient(create_app(appliance), base_url=BASE) as c:
        r = c.get("/api/v1/recordings")
        assert r.status_code == 200 and r.json() == [], r.text
        for take_id in ("rig-applied", "notes"):
            assert c.get(f"/api/v1/recordings/{take_id}").status_code == 404
            assert c.get(f"/api/v1/recordings/{take_id}/file").status_code == 404
            r = c.delete(f"/api/v1/recordings/{take_id}")
            assert r.status_code == 404 and "not a take sidecar" in r.json()["detail"], r.text
    assert rig.exists() and (folder / "notes.json").exists()


def test_the_applied_rig_goes_to_the_state_folder_never_the_recordings_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    base = {"schema_version": 1, "rig": "paper", "cameras": [{"url": f"mock://paper/{i}"} for i in range(2)]}
    config = parse_config({**base, "recording": {"folder": str(tmp_path / "takes")}}, "test")
    assert applied_rig_path(config) == tmp_path / "state" / "rig-applied.json"
    config = parse_config({**base, "recording": {"state_folder": str(tmp_path / "s")}}, "test")
    assert applied_rig_path(config) == tmp_path / "s" / "rig-applied.json"
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "sd"))
    config = parse_config(base, "test")
    assert applied_rig_path(config) == tmp_path / "sd" / "state" / "rig-applied.json"
    same = {"folder": str(tmp_path / "takes"), "state_folder": str(tmp_path / "takes")}
    with pytest.raises(ConfigError, match="holds takes only"):
        build_appliance(parse_config({**base, "recording": same}, "test"))


# -- a full disk ------------------------------------------------------------------------------------------------
class FullDisk:
    """A disk that fills: once `full`, new blocks fail with ENOSPC (a sidecar's temporary file cannot be written,
    free space reads 0) while blocks a file already holds can still be overwritten, as on a real full disk."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.full = threading.Event()
        real_fsync, real_free = os.fsync, takes.free_bytes

        def fsync(fd: int) -> None:
            if self.full.is_set() and os.readlink(f"/proc/self/fd/{fd}").endswith(".tmp"):
                raise OSError(errno.ENOSPC, "No space left on device")
            real_fsync(fd)

        def free(folder: Path) -> int:
            return 0 if self.full.is_set() else real_free(folder)

        monkeypatch.setattr(os, "fsync", fsync)  # only .tmp files fail, only once full
        monkeypatch.setattr(takes, "free_bytes", free)
        monkeypatch.setattr(take_service, "free_bytes", free)


class FillingDiskWriter(FillingWriter):
    """`tests.test_api.FillingWriter` (ENOSPC after a few frame sets) that also fills the `FullDisk`."""

    def __init__(self, inner: Any, fail_after: int, disk: FullDisk) -> None:
        super().__init__(inner, fail_after)
        self.disk = disk

    def write_frameset(self, stats: Mapping[str, Any], t_set_ns: int) -> None:
        if self.left <= 0:
            self.disk.full.set()
        super().write_frameset(stats, t_set_ns)


def test_a_full_disk_ends_the_take_truthfully_stop_is_200_and_the_next_take_is_507(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    disk = FullDisk(monkeypatch)
    appliance = build_appliance(
        make_config(tmp_path),
        writer_factory=lambda p, meta, setup: FillingDiskWriter(
            default_writer_factory(p, meta, setup), 10, disk
        ),
    )
    folder = tmp_path / "takes"
    with TestClient(create_app(appliance), base_url=BASE) as c:
        r = c.post("/api/v1/recordings", json={"name": "fills"})
        assert r.status_code == 201, r.text
        take_id = r.json()["id"]
        take = _ended(c, take_id)
        assert take["state"] == "stopped: disk full" and take["frames"] == 10, take
        assert "disk full" in take["reason"] and take["finalised"] is False
        assert "mvcap recover" in take["error"]
        stopped = c.post(f"/api/v1/recordings/{take_id}/stop", json={})
        assert stopped.status_code == 200, stopped.text
        assert stopped.json()["state"] == take["state"] and stopped.json()["frames"] == 10
        nxt = c.post("/api/v1/recordings", json={"name": "no room"})
        assert nxt.status_code == 507 and "free" in nxt.json()["detail"], nxt.text
        assert [t["id"] for t in c.get("/api/v1/recordings").json()] == [take_id]  # no phantom take
        assert c.get(f"/api/v1/recordings/{take_id}").json()["state"] == take["state"]
    meta = _sidecar(folder, take_id)  # rewritten in place: the temporary file could not be written
    assert meta["state"] == "stopped: disk full" and meta["frames"] == 10 and meta["finalised"] is False
    assert not list(folder.glob("*.tmp")), list(folder.iterdir())
    saved = recover(folder / f"{take_id}.mcap", tmp_path / "recovered.mcap")
    assert saved > 0 and RecordingReader(tmp_path / "recovered.mcap").channel_counts()["/fusion/tracks"] == 10


def test_a_take_whose_file_cannot_be_created_is_refused_and_leaves_nothing(tmp_path: Path) -> None:
    def no_room(path: Path, meta: dict[str, Any], setup: Any) -> Any:
        path.write_bytes(b"")  # what opening a file on a full disk leaves
        raise OSError(errno.ENOSPC, "No space left on device")

    appliance = build_appliance(make_config(tmp_path), writer_factory=no_room)
    with TestClient(create_app(appliance), base_url=BASE) as c:
        r = c.post("/api/v1/recordings", json={"name": "nothing"})
        assert r.status_code == 507, r.text
        assert c.get("/api/v1/recordings").json() == []
        assert not c.get("/api/v1/status").json()["recording"]["active"]
    assert list((tmp_path / "takes").iterdir()) == []


def test_a_write_error_ends_the_take_with_its_reason_and_the_file_stays_recoverable(tmp_path: Path) -> None:
    class BrokenWriter(FillingWriter):
        def write_frameset(self, stats: Mapping[str, Any], t_set_ns: int) -> None:
            self.left -= 1
            if self.left < 0:
                raise OSError(errno.EIO, "Input/output error")
            self.inner.write_frameset(stats, t_set_ns)

    appliance = build_appliance(
        make_config(tmp_path),
        writer_factory=lambda p, meta, setup: BrokenWriter(default_writer_factory(p, meta, setup), 5),
    )
    with TestClient(create_app(appliance), base_url=BASE) as c:
        take_id = c.post("/api/v1/recordings", json={"name": "eio"}).json()["id"]
        take = _ended(c, take_id)
        assert take["state"] == "failed" and take["frames"] == 5 and "Input/output error" in take["reason"]
        assert c.post(f"/api/v1/recordings/{take_id}/stop", json={}).json()["state"] == "failed"
        assert c.post("/api/v1/recordings", json={"name": "next"}).status_code == 201  # the disk has room
    meta = _sidecar(tmp_path / "takes", take_id)
    assert meta["state"] == "failed" and meta["frames"] == 5 and meta["finalised"] is False


# -- download while recording, shutdown ------------------------------------------------------------------------
def test_download_while_recording_is_409_and_shutdown_finalises_the_take_saying_so(tmp_path: Path) -> None:
    appliance = build_appliance(make_config(tmp_path))
    with TestClient(create_app(appliance), base_url=BASE) as c:
        take_id = c.post("/api/v1/recordings", json={"name": "live"}).json()["id"]
        wait_until(lambda: c.get(f"/api/v1/recordings/{take_id}").json()["frames"] >= 5, 30.0, "5 frames")
        r = c.get(f"/api/v1/recordings/{take_id}/file")
        assert r.status_code == 409 and "still recording" in r.json()["detail"], r.text
    # leaving the client closes the appliance, as SIGTERM does
    meta = _sidecar(tmp_path / "takes", take_id)
    assert meta["state"] == "finished" and meta["finalised"] is True and meta["frames"] >= 5
    assert "shutting down" in meta["reason"]
    counts = RecordingReader(tmp_path / "takes" / f"{take_id}.mcap").channel_counts()
    assert counts["/fusion/tracks"] == meta["frames"]


# -- a camera lost during the take -------------------------------------------------------------------------------
class Unpluggable:
    """A real mock camera on a cable that `unplugged` cuts (grabs fail, opens fail) until it is set again."""

    def __init__(self, inner: CameraDevice, unplugged: threading.Event) -> None:
        self.inner = inner
        self.unplugged = unplugged

    @property
    def info(self) -> CameraInfo:
        return self.inner.info

    @property
    def setting_ranges(self) -> Mapping[str, SettingRange]:
        return self.inner.setting_ranges

    def grab(self, timeout_s: float = 1.0) -> Frame:
        if self.unplugged.is_set():
            raise DriverError(self.info.url, "lost control of the camera (unplugged?)")
        return self.inner.grab(timeout_s)

    def apply_settings(self, settings: dict[str, Any]) -> dict[str, Any]:
        return self.inner.apply_settings(settings)

    def close(self) -> None:
        self.inner.close()


def test_a_camera_lost_and_back_during_a_take_is_in_its_sidecar_with_times(tmp_path: Path) -> None:
    unplugged = threading.Event()

    def opener(
        url: str, options: Mapping[str, Any] | None = None, context: CaptureContext | None = None
    ) -> CameraDevice:
        if url.endswith("/1") and unplugged.is_set():
            raise DeviceNotFoundError(url, "no such camera (unplugged)")
        cam = open_camera(url, options, context)
        return Unpluggable(cam, unplugged) if url.endswith("/1") else cam

    config = make_config(tmp_path)
    appliance = build_appliance(config, opener=opener)

    def camera_1(c: TestClient) -> dict[str, Any]:
        cam: dict[str, Any] = c.get("/api/v1/cameras/1").json()
        return cam

    with TestClient(create_app(appliance), base_url=BASE) as c:
        wait_until(lambda: camera_1(c)["connected"], 20.0, "camera 1 streaming")
        take_id = c.post("/api/v1/recordings", json={"name": "lost"}).json()["id"]
        wait_until(lambda: c.get(f"/api/v1/recordings/{take_id}").json()["frames"] >= 5, 30.0, "5 frames")
        unplugged.set()
        wait_until(lambda: not camera_1(c)["connected"], 20.0, "camera 1 lost")
        lost = wait_until(
            lambda: c.get(f"/api/v1/recordings/{take_id}").json()["camera_events"], 5.0, "the loss noted"
        )
        assert lost[0]["camera"] == "b" and lost[0]["event"] == "lost"
        n = c.get(f"/api/v1/recordings/{take_id}").json()["frames"]
        wait_until(lambda: c.get(f"/api/v1/recordings/{take_id}").json()["frames"] > n + 5, 20.0, "going on")
        unplugged.clear()
        wait_until(lambda: camera_1(c)["connected"], 30.0, "camera 1 back")
        wait_until(
            lambda: len(c.get(f"/api/v1/recordings/{take_id}").json()["camera_events"]) >= 2, 5.0, "back"
        )
        stopped = c.post(f"/api/v1/recordings/{take_id}/stop", json={}).json()
        assert stopped["state"] == "finished" and stopped["reason"] == "stopped by request"
    events = _sidecar(tmp_path / "takes", take_id)["camera_events"]
    assert [(e["camera"], e["url"], e["event"]) for e in events] == [
        ("b", "mock://paper/1", "lost"),
        ("b", "mock://paper/1", "back"),
    ]
    assert 0 < events[0]["t_s"] < events[1]["t_s"]


# -- a real disk filling under a real `mvcap run` ---------------------------------------------------------------
@pytest.fixture
def tmpfs_4m(tmp_path: Path) -> Iterator[Path]:
    with small_tmpfs(tmp_path / "tmpfs") as mnt:
        yield mnt


def _fill(folder: Path) -> None:
    """Fill the disk to the last byte with another file, as another program would."""
    with open(folder / ".filler", "wb", buffering=0) as f:
        block = b"\0" * 65536
        try:
            while True:
                f.write(block)
        except OSError as err:
            assert err.errno == errno.ENOSPC
        try:
            while True:
                f.write(b"\0")
        except OSError as err:
            assert err.errno == errno.ENOSPC


def test_real_mvcap_run_on_a_real_full_disk_tells_the_truth(tmp_path: Path, tmpfs_4m: Path) -> None:
    from bench.harness import MvcapRun

    config = tmp_path / "mvcap.toml"
    config.write_text(
        "\n".join(
            [
                "schema_version = 1",
                'rig = "paper"',
                'scene = "walk"',
                "[capture]",
                "fps_hz = 30.0",
                "[recording]",
                f'folder = "{tmpfs_4m}"',
                "min_free_mb = 0.0",  # the floor (1 MiB) still refuses the next take
                f'state_folder = "{tmp_path / "state"}"',
                "[server]",
                'host = "127.0.0.1"',
                *(line for i in range(2) for line in ("[[cameras]]", f'url = "mock://paper/{i}"')),
            ]
        )
        + "\n"
    )
    with (
        MvcapRun(config, tmp_path / "run.log", port=0, startup_timeout_s=120.0) as server,
        httpx.Client(base_url=server.url, timeout=30.0) as http,
    ):
        r = http.post("/api/v1/recordings", json={"name": "real disk"})
        assert r.status_code == 201, r.text
        take_id = r.json()["id"]
        # 2 s: the writer has flushed a chunk (it does every second), so even a file the full disk cut has frames
        wait_until(lambda: http.get(f"/api/v1/recordings/{take_id}").json()["frames"] >= 60, 60.0, "frames")
        _fill(tmpfs_4m)
        take = wait_until(
            lambda: (t := http.get(f"/api/v1/recordings/{take_id}").json())["state"] != "recording" and t,
            60.0,
            "the take ending on the full disk",
        )
        assert take["state"] == "stopped: disk full" and take["frames"] >= 10, take
        stopped = http.post(f"/api/v1/recordings/{take_id}/stop", json={})
        assert stopped.status_code == 200 and stopped.json()["state"] == take["state"], stopped.text
        nxt = http.post("/api/v1/recordings", json={"name": "no room"})
        assert nxt.status_code == 507, nxt.text
        assert [t["id"] for t in http.get("/api/v1/recordings").json()] == [take_id]
        assert server.proc.poll() is None, server.log_text()
    meta = _sidecar(tmpfs_4m, take_id)
    assert meta["state"] == take["state"] and meta["frames"] == take["frames"], (meta, take)
    assert not list(tmpfs_4m.glob("*.tmp")), list(tmpfs_4m.iterdir())
    (tmpfs_4m / ".filler").unlink()
    mcap = tmpfs_4m / f"{take_id}.mcap"
    if meta["finalised"]:
        counts = RecordingReader(mcap).channel_counts()
        assert counts.get("/fusion/tracks", 0) > 0, (counts, meta, mcap.stat().st_size)
        fused = counts["/fusion/tracks"]
    else:
        recover(mcap, tmp_path / "recovered.mcap")
        fused = RecordingReader(tmp_path / "recovered.mcap").channel_counts()["/fusion/tracks"]
    assert fused > 0, meta
