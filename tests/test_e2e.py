"""End to end: a real `mvcap run` subprocess (mock cameras, 127.0.0.1, a free port) driven over REST and the
WebSocket the way a studio's scripts would; then SIGTERM and SIGKILL in the middle of a take."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.sync.client import connect

from appliance.recording import RecordingReader, recover
from bench.harness import MvcapRun
from mvcap.errors import MvcapError
from tests.waiting import wait_until

pytestmark = [pytest.mark.slow, pytest.mark.e2e]

MVCAP = [sys.executable, "-m", "cli"]
TOKEN = "e2e-token-123"


def write_config(tmp: Path, token: str | None = None, cameras: int = 4, fps: float = 60.0) -> Path:
    lines = [
        "schema_version = 1",
        'rig = "paper"',
        'scene = "walk"',
        "[capture]",
        f"fps_hz = {fps}",
        "[recording]",
        f'folder = "{tmp / "takes"}"',
        "min_free_mb = 1.0",
        "[server]",
        'host = "127.0.0.1"',
    ]
    if token:
        lines.append(f'token = "{token}"')
    for i in range(cameras):
        lines += ["[[cameras]]", f'url = "mock://paper/{i}"']
    path = tmp / "mvcap.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@contextmanager
def mvcap_run(
    config: Path, env: dict[str, str] | None = None
) -> Iterator[tuple[subprocess.Popen[bytes], str]]:
    """`mvcap run` on a free port (bench's harness), healthy; killed on exit if it still runs."""
    log_path = config.with_name(f"mvcap-run-{time.monotonic_ns()}.log")
    with MvcapRun(config, log_path, port=0, env=env, startup_timeout_s=60) as server:
        base = server.url  # read from the line it prints once it listens
        assert base.startswith("http://127.0.0.1:") and server.n_cameras > 0, server.log_text()
        assert httpx.get(f"{base}/api/v1/health", timeout=5).status_code == 200
        yield server.proc, base


def auth(token: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"} if token else {}


def wait_frames(base: str, take_id: str, n: int, timeout_s: float = 30.0) -> dict[str, Any]:
    def take() -> dict[str, Any] | None:
        t: dict[str, Any] = httpx.get(f"{base}/api/v1/recordings/{take_id}", timeout=5).json()
        return t if t["frames"] >= n else None

    return wait_until(take, timeout_s, f"take {take_id} reaching {n} frames", poll_s=0.2)


def recovered_fused_frames(broken: Path, probe: Path) -> int:
    """How many fused frames `recover` would save from the take being written now (0 while none is)."""
    try:
        recover(broken, probe)
        return RecordingReader(probe).channel_counts().get("/fusion/tracks", 0)
    except MvcapError:
        return 0


def test_live_appliance_rest_websocket_take_download_and_token(tmp_path: Path) -> None:
    config = write_config(tmp_path, token=TOKEN)
    with mvcap_run(config) as (_proc, base):
        h = auth(TOKEN)
        # the token guards every mutation
        assert httpx.post(f"{base}/api/v1/recordings", json={"name": "x"}, timeout=5).status_code == 401
        assert httpx.post(f"{base}/api/v1/capture/start", json={}, timeout=5).status_code == 401
        assert (
            httpx.post(f"{base}/api/v1/capture/start", json={}, headers=h, timeout=10).json()["running"]
            is True
        )
        r = httpx.post(f"{base}/api/v1/recordings", json={"name": "e2e walk"}, headers=h, timeout=10)
        assert r.status_code == 201, r.text
        take_id = r.json()["id"]

        ws_url = base.replace("http://", "ws://") + "/api/v1/live"
        msgs: list[dict[str, Any]] = []
        with connect(ws_url, open_timeout=10) as ws:
            end = time.monotonic() + 30
            while len(msgs) < 120 and time.monotonic() < end:
                msgs.append(json.loads(ws.recv(timeout=5)))
        assert len(msgs) >= 100
        with_markers = [m for m in msgs if m["markers"]]
        assert len(with_markers) >= 100
        assert all({"id", "p"} <= set(mk) for m in with_markers for mk in m["markers"])
        assert all(set(m["timestamps_ns"]) >= {"exposure", "grab", "detected", "fused", "sent"} for m in msgs)
        frames = [m["frame"] for m in msgs]
        assert frames == sorted(frames), [(m["frame"], m["set"]) for m in msgs]
        first, last = with_markers[0]["markers"][0]["p"], with_markers[-1]["markers"][0]["p"]
        assert first != last  # the actor walks

        status = httpx.get(f"{base}/api/v1/status", timeout=5).json()
        assert status["state"].startswith("recording")
        assert status["latency_ms"]["exposure_to_sent"]["n"] > 0
        wait_frames(base, take_id, 60)
        stopped = httpx.post(
            f"{base}/api/v1/recordings/{take_id}/stop", json={}, headers=h, timeout=30
        ).json()
        assert stopped["state"] == "finished"

        listed = httpx.get(f"{base}/api/v1/recordings", timeout=5).json()
        assert take_id in [t["id"] for t in listed]
        dl = httpx.get(f"{base}/api/v1/recordings/{take_id}/file", timeout=30)
        assert dl.status_code == 200
        path = tmp_path / "download.mcap"
        path.write_bytes(dl.content)
        reader = RecordingReader(path)
        counts = reader.channel_counts()
        assert counts["/fusion/tracks"] == stopped["frames"]
        assert counts["/timing/frameset"] == stopped["frames"]
        blob_channels = [c for c in counts if c.startswith("/cameras/")]
        assert len(blob_channels) == 4
        framesets = list(reader.framesets())
        assert sum(counts[c] for c in blob_channels) == sum(s["cameras"] for s in framesets)
        assert sum(s["complete"] for s in framesets) > 0
        fused = list(reader.fused())
        assert len(fused) == stopped["frames"] and set(fused[0].timestamps_ns) >= {"exposure", "fused"}
        assert reader.labels and reader.rig() is not None


def test_sigterm_during_a_take_leaves_a_finalised_file_and_systemd_heard_ready_and_watchdog(
    tmp_path: Path,
) -> None:
    name = f"mvcap-test-{os.getpid()}-{time.monotonic_ns()}"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind("\0" + name)  # abstract socket, given to the child as '@name' like systemd does
    notify.settimeout(0.5)
    received: list[str] = []
    done = threading.Event()

    def listen() -> None:  # like systemd, read as the messages come
        while not done.is_set():
            try:
                received.append(notify.recv(4096).decode())
            except TimeoutError:
                continue

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    config = write_config(tmp_path)
    env = {"NOTIFY_SOCKET": f"@{name}", "WATCHDOG_USEC": "400000"}
    try:
        with mvcap_run(config, env) as (proc, base):
            take_id = httpx.post(f"{base}/api/v1/recordings", json={"name": "term"}, timeout=10).json()["id"]
            wait_frames(base, take_id, 30)
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
        wait_until(lambda: "STOPPING=1" in received, 5.0, "STOPPING=1 read from the notify socket")
    finally:
        done.set()
        listener.join(5)
        notify.close()
    assert any(m.startswith("READY=1") for m in received)
    assert received.count("WATCHDOG=1") >= 2
    assert "STOPPING=1" in received
    meta = json.loads((tmp_path / "takes" / f"{take_id}.json").read_text())
    assert meta["state"] == "finished" and meta["frames"] >= 30
    counts = RecordingReader(tmp_path / "takes" / f"{take_id}.mcap").channel_counts()
    assert counts["/fusion/tracks"] == meta["frames"]


def test_sigkill_during_a_take_then_mvcap_recover_gives_a_readable_file(tmp_path: Path) -> None:
    config = write_config(tmp_path)
    with mvcap_run(config) as (proc, base):
        take_id = httpx.post(f"{base}/api/v1/recordings", json={"name": "kill"}, timeout=10).json()["id"]
        wait_frames(base, take_id, 150)
        broken = tmp_path / "takes" / f"{take_id}.mcap"
        # the writer closes a chunk per second of data: wait until closed chunks hold 60 fused frames
        wait_until(
            lambda: recovered_fused_frames(broken, tmp_path / "probe.mcap") >= 60,
            30.0,
            "60 fused frames in closed chunks",
            poll_s=0.2,
        )
        proc.kill()
        proc.wait(timeout=10)
    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run(
        [*MVCAP, "recover", str(broken), "--out", str(fixed)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    assert "messages recovered" in r.stdout
    reader = RecordingReader(fixed)
    assert reader.channel_counts()["/fusion/tracks"] >= 60
    assert len(list(reader.fused())) >= 60

    # a fresh appliance on the same folder marks the take as interrupted and says how to repair it
    with mvcap_run(config) as (_proc, base):
        take = httpx.get(f"{base}/api/v1/recordings/{take_id}", timeout=5).json()
        assert take["state"] == "interrupted" and "mvcap recover" in take["error"]
