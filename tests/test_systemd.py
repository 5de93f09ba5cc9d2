"""The systemd unit passes `systemd-analyze verify` with no output at all, and the notify protocol (READY,
WATCHDOG, abstract `@` sockets) reaches a socket like systemd's. The e2e test checks READY/WATCHDOG from a real
`mvcap run`.

`systemd-analyze verify` checks that ExecStart exists, so the test copies the unit with ExecStart pointed at
this venv's `mvcap` (the shipped unit points at /opt/mvcap/.venv/bin/mvcap, the install path).
"""

from __future__ import annotations

import contextlib
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from appliance import sdnotify

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "mvcap.service"
INSTALL_EXEC = "/opt/mvcap/.venv/bin/mvcap"
needs_analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed"
)


def unit_for_here(tmp_path: Path, text: str | None = None) -> Path:
    mvcap = Path(sys.executable).with_name("mvcap")
    assert mvcap.exists(), "the venv has no mvcap entry point; pip install -e ."
    body = (text or UNIT.read_text()).replace(INSTALL_EXEC, str(mvcap))
    path = tmp_path / "mvcap.service"
    path.write_text(body)
    return path


def verify(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["systemd-analyze", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=path.parent,
        check=False,
    )


@needs_analyze
def test_unit_verifies_without_any_warning(tmp_path: Path) -> None:
    r = verify(unit_for_here(tmp_path))
    assert r.returncode == 0
    assert r.stderr == "" and r.stdout == ""  # it exits 0 on warnings, so any output fails


@needs_analyze
def test_verify_check_would_catch_a_broken_unit(tmp_path: Path) -> None:
    broken = UNIT.read_text().replace("WatchdogSec=10", "WatchdogSec=ten\nBogus=1")
    r = verify(unit_for_here(tmp_path, broken))
    assert "Bogus" in r.stderr


def test_unit_has_the_appliance_settings() -> None:
    text = UNIT.read_text()
    lines = {
        line.split("=", 1)[0]: line.split("=", 1)[1]
        for line in text.splitlines()
        if "=" in line and not line.startswith("#")
    }
    assert lines["Type"] == "notify"
    assert lines["Restart"] == "on-failure"
    assert int(lines["WatchdogSec"]) > 0
    assert lines["NoNewPrivileges"] == "yes"
    assert lines["ProtectSystem"] == "strict"
    assert lines["ReadWritePaths"] == "/var/lib/mvcap"  # only the recordings (state) folder
    assert lines["StateDirectory"] == "mvcap"
    assert set(lines["SupplementaryGroups"].split()) == {"video", "dialout"}
    assert lines["ExecStart"].startswith(INSTALL_EXEC + " run")


@pytest.mark.parametrize("abstract", [True, False])
def test_notify_reaches_the_socket_and_never_blocks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, abstract: bool
) -> None:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"mvcap-notify-{tmp_path.name}"
        sock.bind("\0" + name)
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
    else:
        path = tmp_path / "notify.sock"
        sock.bind(str(path))
        monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    sock.settimeout(2)
    try:
        assert sdnotify.notify("READY=1")
        assert sock.recv(100) == b"READY=1"
        # a reader that stopped reading: the queue fills and notify drops instead of blocking the caller
        sent = [sdnotify.notify("WATCHDOG=1") for _ in range(2000)]
        assert sent[0] and not all(sent)
    finally:
        sock.close()


def test_notify_is_a_no_op_outside_systemd(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert sdnotify.notify("READY=1") is False


def test_watchdog_interval_is_half_of_watchdogsec(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "10000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert sdnotify.watchdog_interval_s() == 5.0
    monkeypatch.setenv("WATCHDOG_PID", "1")  # meant for another process
    assert sdnotify.watchdog_interval_s() is None
    monkeypatch.delenv("WATCHDOG_USEC")
    assert sdnotify.watchdog_interval_s() is None


class BlockingTracker:
    """A tracker that hangs on its first frame set until released: a stalled pipeline."""

    def __init__(self) -> None:
        import threading

        self.release = threading.Event()
        self.entered = threading.Event()
        self.last_local_tracks: list[object] = []

    def step(self, blobs: object, frame_index: int, t_ns: int) -> object:
        self.entered.set()
        self.release.wait(10)
        raise RuntimeError("released")

    def reset(self) -> None:
        pass


def test_stalled_pipeline_stops_pinging_the_watchdog(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import time

    import numpy as np

    from appliance.capture import CapturedFrame, FrameSetAssembler
    from appliance.pipeline import Pipeline
    from mvcap.messages import Frame

    path = tmp_path / "wd.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.3)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", "100000")  # ping every 50 ms
    asm = FrameSetAssembler(1, 10_000_000, 10_000_000)
    tracker = BlockingTracker()
    pipe = Pipeline(asm, tracker, lambda live: None, 1, detector=lambda i, f, k: None)  # type: ignore[arg-type, return-value]
    pipe.start()

    def pings(window_s: float) -> int:
        n, end = 0, time.monotonic() + window_s
        while time.monotonic() < end:
            with contextlib.suppress(TimeoutError):
                n += sock.recv(100) == b"WATCHDOG=1"
        return n

    try:
        assert pings(0.5) >= 3  # idle but alive: pings
        t = time.monotonic_ns()
        asm.add(CapturedFrame(0, Frame(0, 0, 0, t, t, np.zeros((2, 2), np.uint8)), None, t))
        assert tracker.entered.wait(5)
        pings(0.1)  # drain what was queued before the stall
        assert pings(0.6) == 0  # stalled: silence, so systemd would restart us
        tracker.release.set()
        assert pings(0.5) >= 3  # recovered (the failed set is counted as an error)
        assert pipe.metrics.errors == 1
    finally:
        tracker.release.set()
        pipe.stop()
        pipe.join(5)
        sock.close()
