"""The fault suite: a real `mvcap run` (loopback, a free port) made to suffer what a studio's appliance meets,
each fault bounded in time, checked from outside (REST, the WebSocket, files, the CLI). docs/reliability.md
lists the faults, what the appliance promises for each, and the test here that proves it.

- 50 WebSocket clients and 5 that stop reading, for 20 s;
- SIGKILL in the middle of a take, then a restart and `mvcap recover`; SIGTERM while recording, and with capture
  stopped after WebSocket clients came and went;
- the disk filling up under a take (a 4 MB tmpfs; skipped where mounting is not allowed);
- an Aravis fake GigE camera that vanishes in the middle of a take and comes back;
- a trigger box (the pty emulator) that sends garbage, is unplugged and plugged back during a take.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import gc
import json
import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.asyncio.client import ClientConnection, connect

from appliance.recording import RecordingReader
from bench.harness import MvcapRun
from drivers.trigger_emulator import TriggerEmulator
from tests.cli import run_mvcap
from tests.faultkit import (
    client,
    mvcap_server,
    rss_kb,
    small_tmpfs,
    start_take,
    wait_take_frames,
    write_config,
)
from tests.waiting import wait_until, wait_until_async

pytestmark = [pytest.mark.slow, pytest.mark.e2e]

SIGTERM_BOUND_S = 3.0
"""Every shutdown path finishes within this (issue 11): systemd's stop must never end in SIGKILL."""


def _live_url(server: MvcapRun) -> str:
    return server.url.replace("http://", "ws://") + "/api/v1/live"


def _port(server: MvcapRun) -> int:
    return int(server.url.rsplit(":", 1)[1])


def _sidecar(folder: Path, take_id: str) -> dict[str, Any]:
    meta: dict[str, Any] = json.loads((folder / f"{take_id}.json").read_text())
    return meta


def _exposure_span_s(mcap: Path) -> float:
    """Seconds from the first to the last fused frame's exposure in a take file."""
    stamps = [f.timestamps_ns["exposure"] for f in RecordingReader(mcap).fused()]
    assert stamps, f"{mcap}: no fused frames"
    return (max(stamps) - min(stamps)) / 1e9


def _sigterm_s(server: MvcapRun) -> float:
    """SIGTERM the server; the seconds until it exited (it is killed after 30 s, and that fails the test)."""
    t0 = time.monotonic()
    server.proc.send_signal(signal.SIGTERM)
    try:
        server.proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail(f"mvcap run still runs 30 s after SIGTERM; its log ends: {server.log_text()[-1500:]}")
    return time.monotonic() - t0


# -- WebSocket load ------------------------------------------------------------------------------------------
HEALTHY_CLIENTS = 50
STALLED_CLIENTS = 5
LOAD_S = 20.0
RSS_GROWTH_BOUND_KB = 30 * 1024


def _stalled_client(port: int) -> socket.socket:
    """A WebSocket client that completes the handshake, then never reads again (a tiny receive buffer, so that
    the server's send buffer fills within seconds)."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.settimeout(60)
    s.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(
        (
            f"GET /api/v1/live HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    head = b""
    while not head.endswith(b"\r\n\r\n"):  # byte by byte: not one byte of the frames after it
        byte = s.recv(1)
        assert byte, "the server closed the connection during the handshake"
        head += byte
    assert head.split(b"\r\n", 1)[0].split()[1] == b"101", head
    return s


def _dropped_by_server(s: socket.socket, timeout_s: float = 20.0) -> bool:
    """Read what the server queued for a stalled client: True when the connection then ends (a close frame and
    EOF, or a reset), False if the server is still sending after `timeout_s`."""
    end = time.monotonic() + timeout_s
    s.settimeout(1.0)
    try:
        while time.monotonic() < end:
            try:
                if not s.recv(1 << 16):
                    return True
            except TimeoutError:
                continue
    except (ConnectionResetError, BrokenPipeError):
        return True
    finally:
        s.close()
    return False


async def _count_messages(ws: ClientConnection, counts: list[int], i: int) -> None:
    with contextlib.suppress(Exception):  # the connection closing ends the count; checked through `counts`
        async for _ in ws:
            counts[i] += 1


async def _websocket_load(server: MvcapRun) -> dict[str, Any]:
    """Run the load; what was measured."""
    port = _port(server)
    async with httpx.AsyncClient(base_url=server.url, timeout=30.0) as http:

        async def live() -> dict[str, Any]:
            status: dict[str, Any] = (await http.get("/api/v1/status")).json()
            return dict(status["live"])

        healthy = await asyncio.gather(
            *(connect(_live_url(server), open_timeout=60, max_size=None) for _ in range(HEALTHY_CLIENTS))
        )
        stalled = await asyncio.gather(
            *(asyncio.to_thread(_stalled_client, port) for _ in range(STALLED_CLIENTS))
        )
        counts = [0] * HEALTHY_CLIENTS
        readers = [asyncio.create_task(_count_messages(ws, counts, i)) for i, ws in enumerate(healthy)]

        async def all_connected() -> bool:
            return bool((await live())["clients"] >= HEALTHY_CLIENTS + STALLED_CLIENTS)

        await wait_until_async(all_connected, 60.0, "every client connected", poll_s=0.2)
        # Warm-up: every healthy client receiving (a few frames each, so the queues are past their start), and
        # what start-up loads in the background (kernels, solver: tens of MB) loaded.
        await wait_until_async(lambda: min(counts) >= 3, 60.0, "every healthy client receiving", poll_s=0.2)

        async def warm() -> bool:
            return bool((await http.get("/api/v1/status")).json()["pipeline"]["warm"])

        await wait_until_async(warm, 60.0, "the background loads done", poll_s=0.2)
        start, counts0, rss0 = await live(), list(counts), rss_kb(server.pid)
        await asyncio.sleep(LOAD_S)  # the load itself (not a wait for a condition)
        stop, counts1, rss1 = await live(), list(counts), rss_kb(server.pid)
        for ws in healthy:
            await ws.close()
        await asyncio.gather(*readers)
        dropped = await asyncio.gather(*(asyncio.to_thread(_dropped_by_server, s) for s in stalled))
    published = stop["published"] - start["published"]
    return {
        "published": published,
        "ratios": [(c1 - c0) / published for c0, c1 in zip(counts0, counts1, strict=True)],
        "live_start": start,
        "live_stop": stop,
        "rss_growth_kb": rss1 - rss0,
        "rss_kb": (rss0, rss1),
        "dropped": dropped,
    }


def test_50_websocket_clients_keep_the_rate_5_stalled_ones_are_dropped_and_memory_stays_flat(
    tmp_path: Path,
) -> None:
    with mvcap_server(write_config(tmp_path, fps_hz=30.0)) as server:
        m = asyncio.run(_websocket_load(server))
        alive = server.proc.poll() is None
    assert alive, server.log_text()[-2000:]
    assert m["published"] >= 0.5 * 30 * LOAD_S, m  # the pipeline ran at (about) its rate under the load
    assert min(m["ratios"]) >= 0.95, (sorted(m["ratios"])[:5], m["published"])
    assert m["live_stop"]["stalled_disconnects"] >= STALLED_CLIENTS, m
    assert m["live_stop"]["clients"] == HEALTHY_CLIENTS, m  # the stalled ones are gone, the healthy ones not
    assert all(m["dropped"]), m["dropped"]
    assert m["rss_growth_kb"] <= RSS_GROWTH_BOUND_KB, m["rss_kb"]


# -- SIGKILL and SIGTERM -------------------------------------------------------------------------------------
TAKE_S = 25.0


def test_sigkill_mid_take_marks_it_interrupted_and_recover_keeps_90_percent_of_its_seconds(
    tmp_path: Path,
) -> None:
    config = write_config(tmp_path)
    takes = tmp_path / "takes"
    with mvcap_server(config) as server, client(server) as http:
        take_id = start_take(http, "killed")["id"]
        wait_take_frames(http, take_id, 1)  # frames flowing (the cameras take a while on a loaded machine)
        t0 = time.monotonic()
        time.sleep(TAKE_S)  # the take runs its length
        recorded_s = http.get(f"/api/v1/recordings/{take_id}").json()["duration_s"]
        server.proc.kill()
        wall_s = time.monotonic() - t0
        server.proc.wait(timeout=20)
    assert _sidecar(takes, take_id)["state"] == "recording"  # what the dead process left

    with mvcap_server(config) as server, client(server) as http:
        listed = {t["id"]: t for t in http.get("/api/v1/recordings").json()}
        assert listed[take_id]["state"] == "interrupted", listed[take_id]
        assert "mvcap recover" in (listed[take_id]["error"] or "")
        assert http.get(f"/api/v1/recordings/{take_id}").json()["state"] == "interrupted"
    assert _sidecar(takes, take_id)["state"] == "interrupted"

    fixed = tmp_path / "recovered.mcap"
    r = run_mvcap("recover", str(takes / f"{take_id}.mcap"), "--out", str(fixed), timeout_s=120)
    assert r.returncode == 0, r.stderr
    kept_s = _exposure_span_s(fixed)
    why = f"recover kept {kept_s:.1f} s of a take that ran {wall_s:.1f} s ({recorded_s:.1f} s recorded)"
    assert kept_s >= 0.9 * recorded_s, why  # what the take had recorded: recover loses at most its last chunk
    assert kept_s >= 0.9 * wall_s, why  # and the take recorded while it ran


@pytest.mark.parametrize("situation", ["recording", "capture stopped, websocket clients came and went"])
def test_sigterm_finalises_within_3_s(tmp_path: Path, situation: str) -> None:
    takes = tmp_path / "takes"
    take_id = None
    with mvcap_server(write_config(tmp_path)) as server, client(server) as http:
        if situation == "recording":
            take_id = start_take(http, "terminated")["id"]
            wait_take_frames(http, take_id, 60)
        else:
            assert http.post("/api/v1/capture/stop", json={}).json()["running"] is False
            url = _live_url(server)

            async def come_and_go() -> None:
                for _ in range(3):
                    clients = await asyncio.gather(*(connect(url, open_timeout=30) for _ in range(5)))
                    for ws in clients:
                        await ws.close()
                async with connect(url, open_timeout=30):
                    pass  # and one more left open
                await asyncio.sleep(0.2)

            asyncio.run(come_and_go())
        elapsed_s = _sigterm_s(server)
        code = server.proc.returncode
    assert elapsed_s <= SIGTERM_BOUND_S, f"exit took {elapsed_s:.1f} s ({situation})"
    assert code in (0, -signal.SIGTERM), code  # uvicorn re-raises SIGTERM once shut down; systemd: success
    if take_id is not None:
        meta = _sidecar(takes, take_id)
        assert meta["state"] == "finished" and meta["frames"] >= 60, meta
        counts = RecordingReader(takes / f"{take_id}.mcap").channel_counts()
        assert counts["/fusion/tracks"] == meta["frames"]


# -- disk full -----------------------------------------------------------------------------------------------
@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 4 MB tmpfs at tmp_path/small; skipped where mounting is not allowed (not root, a container)."""
    with small_tmpfs(tmp_path / "small") as mnt:
        yield mnt


@pytest.mark.parametrize(("min_free_mb", "how"), [(1.0, "below min_free_mb"), (0.0, "ENOSPC")])
def test_disk_full_stops_the_take_cleanly_truthfully_and_refuses_the_next_with_507(
    tmp_path: Path, small_disk: Path, min_free_mb: float, how: str
) -> None:
    config = write_config(tmp_path, folder=small_disk, min_free_mb=min_free_mb)
    with mvcap_server(config) as server, client(server) as http:
        take_id = start_take(http, "fills the disk")["id"]
        take = wait_until(
            lambda: (t := http.get(f"/api/v1/recordings/{take_id}").json())["state"] != "recording" and t,
            120.0,
            f"the take stopping by itself when the disk is full ({how})",
            poll_s=0.5,
        )
        assert "disk full" in take["state"], take
        stopped = http.post(f"/api/v1/recordings/{take_id}/stop", json={})
        assert stopped.status_code == 200, stopped.text  # stopping a take that ended is no error
        assert stopped.json()["state"] == take["state"]
        nxt = http.post("/api/v1/recordings", json={"name": "no room"})
        assert nxt.status_code == 507, nxt.text
        listed = [t["id"] for t in http.get("/api/v1/recordings").json()]
        assert listed == [take_id], listed  # no phantom take
        status = http.get("/api/v1/status").json()
        assert not status["recording"]["active"]
        assert server.proc.poll() is None
    meta = _sidecar(small_disk, take_id)
    assert meta["state"] == take["state"] and meta["frames"] == take["frames"], (meta, take)
    assert not list(small_disk.glob("*.tmp")), list(small_disk.iterdir())
    mcap = small_disk / f"{take_id}.mcap"
    try:
        fused = RecordingReader(mcap).channel_counts().get("/fusion/tracks", 0)
    except Exception:  # not finalised (the disk was full): then `mvcap recover` must save it
        fixed = tmp_path / "recovered.mcap"
        r = run_mvcap("recover", str(mcap), "--out", str(fixed), timeout_s=120)
        assert r.returncode == 0, r.stderr
        fused = RecordingReader(fixed).channel_counts().get("/fusion/tracks", 0)
    assert fused > 0 and meta["frames"] > 0, (fused, meta)


# -- camera loss (Aravis fake GigE camera) -------------------------------------------------------------------
def _aravis() -> Any:
    try:
        from drivers.aravis import load_aravis

        return load_aravis()
    except Exception as err:
        if os.environ.get("MVCAP_REQUIRE_ARAVIS"):
            raise
        pytest.skip(f"Aravis not importable: {err}")


def _camera(http: httpx.Client, url: str) -> dict[str, Any]:
    status = http.get("/api/v1/status").json()
    return next(c for c in status["cameras"] if c["url"] == url)


@pytest.mark.aravis
def test_camera_lost_and_back_mid_take_the_take_goes_on_and_says_so(tmp_path: Path) -> None:
    arv = _aravis()
    lost = "aravis://127.0.0.1"
    fake = arv.GvFakeCamera.new("127.0.0.1", "MVCAPFAULT")
    wait_until(fake.is_running, 10.0, "the GigE fake camera running")
    cameras = [f"mock://paper/{i}" for i in range(3)] + [lost]
    config = write_config(tmp_path, cameras=cameras, fps_hz=30.0)
    text = config.read_text().replace(
        f'url = "{lost}"', f'url = "{lost}"\noptions = {{ width = 752, height = 480, buffer_count = 4 }}'
    )
    config.write_text(text)
    takes = tmp_path / "takes"
    try:
        with mvcap_server(config) as server, client(server) as http:
            wait_until(
                lambda: _camera(http, lost)["connected"], 60.0, "the Aravis camera streaming", poll_s=0.5
            )
            name = _camera(http, lost)["name"]
            take_id = start_take(http, "camera lost")["id"]
            wait_take_frames(http, take_id, 60)
            del fake
            gc.collect()  # the GigE fake stops with its last reference: the camera is unplugged
            wait_until(
                lambda: not _camera(http, lost)["connected"], 60.0, "the status saying the camera is lost"
            )
            status = http.get("/api/v1/status").json()
            assert "degraded" in status["state"], status["state"]
            n = http.get(f"/api/v1/recordings/{take_id}").json()["frames"]
            wait_take_frames(http, take_id, n + 60)  # the take goes on with the 3 cameras left
            fake = arv.GvFakeCamera.new("127.0.0.1", "MVCAPFAULT")
            wait_until(fake.is_running, 10.0, "the GigE fake camera running again")
            wait_until(lambda: _camera(http, lost)["connected"], 90.0, "the camera back", poll_s=0.5)
            assert _camera(http, lost)["reconnects"] >= 1
            stopped = http.post(f"/api/v1/recordings/{take_id}/stop", json={}).json()
            assert stopped["state"] == "finished", stopped
            _sigterm_s(server)
            log = server.log_text()
    finally:
        del fake
        gc.collect()
    assert "Traceback" not in log, log[-3000:]
    meta = _sidecar(takes, take_id)
    # the sidecar tells the camera was lost during the take, when (s into the take), and which
    events = [e for e in meta.get("camera_events", []) if e["url"] == lost or e["camera"] == name]
    assert [e["event"] for e in events][:1] == ["lost"], meta
    assert 0 < events[0]["t_s"] <= meta["duration_s"], meta


# -- trigger garbage and unplug (pty emulator) ---------------------------------------------------------------
def test_trigger_garbage_and_unplug_mid_take_the_take_goes_on_and_status_reports_it(tmp_path: Path) -> None:
    link = tmp_path / "ttyMVCAPFAULT"
    emu = TriggerEmulator(link_path=link)
    emu.start()
    config = write_config(tmp_path)
    config.write_text(config.read_text() + f'[trigger]\nurl = "{link}"\n')
    try:
        with mvcap_server(config) as server, client(server) as http:

            def trigger() -> dict[str, Any]:
                t: dict[str, Any] = http.get("/api/v1/status").json()["trigger"]
                return t

            wait_until(
                lambda: trigger()["connected"] and trigger()["running"], 60.0, "the trigger box running"
            )
            take_id = start_take(http, "trigger faults")["id"]
            wait_take_frames(http, take_id, 30)
            for _ in range(20):
                emu.inject_garbage(os.urandom(48).replace(b"\n", b"") + b"\n")
                emu.inject_garbage(b"T 12 x\n")
            wait_until(lambda: trigger()["garbage_lines"] >= 20, 30.0, "garbage counted in the status")
            n = http.get(f"/api/v1/recordings/{take_id}").json()["frames"]
            wait_take_frames(http, take_id, n + 30)

            emu.unplug()
            wait_until(lambda: not trigger()["connected"], 30.0, "the status saying the box is unplugged")
            t = trigger()
            assert t["synchronised"] is False and t["disconnects"] >= 1, t
            n = http.get(f"/api/v1/recordings/{take_id}").json()["frames"]
            wait_take_frames(http, take_id, n + 30)  # the take goes on, free-running

            emu = TriggerEmulator(link_path=link)  # plugged back in at the same path
            emu.start()
            wait_until(lambda: trigger()["connected"] and trigger()["running"], 60.0, "the box back, pulsing")
            assert trigger()["reconnects"] >= 1
            n = http.get(f"/api/v1/recordings/{take_id}").json()["frames"]
            wait_take_frames(http, take_id, n + 30)
            stopped = http.post(f"/api/v1/recordings/{take_id}/stop", json={}).json()
            assert stopped["state"] == "finished", stopped
            assert http.get("/api/v1/health").json()["pipeline_alive"] is True
            assert server.proc.poll() is None
            _sigterm_s(server)
            log = server.log_text()
    finally:
        emu.stop()
    assert "Traceback" not in log, log[-3000:]
