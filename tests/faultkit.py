"""What the fault suite (`tests/test_faults.py`, `tests/test_fuzz_api.py`) shares: a config file for a real
`mvcap run`, the server on a free loopback port (`bench.harness.MvcapRun`), an HTTP client on it, the server's
RSS, and waiting for a take to grow. Black-box only: the CLI, REST, the WebSocket and files, nothing imported
from the appliance, so refactoring its insides does not break these tests.
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from bench.harness import MvcapRun
from tests.waiting import wait_until

TOKEN = "fault-suite-token-123"
STARTUP_TIMEOUT_S = 120.0
"""`mvcap run` needs ~20 s to serve on the loaded 2-core machine; generous, as every wait here."""


def write_config(
    tmp: Path,
    *,
    cameras: list[str] | None = None,
    fps_hz: float = 60.0,
    token: str | None = TOKEN,
    folder: Path | None = None,
    min_free_mb: float = 1.0,
) -> Path:
    """`tmp/mvcap.toml`: the paper rig filming the walk, 4 mock cameras unless `cameras` (URLs) says otherwise;
    the token set unless `token` is None."""
    urls = cameras if cameras is not None else [f"mock://paper/{i}" for i in range(4)]
    lines = ["schema_version = 1", 'rig = "paper"', 'scene = "walk"']
    lines += ["[capture]", f"fps_hz = {fps_hz}"]
    lines += ["[recording]", f'folder = "{folder or tmp / "takes"}"', f"min_free_mb = {min_free_mb}"]
    lines += ["[server]", 'host = "127.0.0.1"']
    if token:
        lines.append(f'token = "{token}"')
    for url in urls:
        lines += ["[[cameras]]", f'url = "{url}"']
    path = tmp / "mvcap.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@contextmanager
def mvcap_server(config: Path, env: dict[str, str] | None = None) -> Iterator[MvcapRun]:
    """`mvcap run --config CONFIG` on a free port, healthy; killed on exit if it still runs."""
    log = config.with_name(f"mvcap-run-{len(list(config.parent.glob('mvcap-run-*.log')))}.log")
    with MvcapRun(config, log, port=0, env=env, startup_timeout_s=STARTUP_TIMEOUT_S) as server:
        assert server.url.startswith("http://127.0.0.1:"), server.log_text()
        yield server


def client(server: MvcapRun, token: str | None = TOKEN) -> httpx.Client:
    """An HTTP client on the server, with the token, and timeouts generous for a loaded machine."""
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=server.url, headers=headers, timeout=30.0)


def rss_kb(pid: int) -> int:
    """VmRSS of a process, kB (from /proc/PID/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS in /proc/{pid}/status")


def start_take(http: httpx.Client, name: str) -> dict[str, Any]:
    r = http.post("/api/v1/recordings", json={"name": name})
    assert r.status_code == 201, r.text
    take: dict[str, Any] = r.json()
    return take


def wait_take_frames(http: httpx.Client, take_id: str, n: int, timeout_s: float = 60.0) -> dict[str, Any]:
    """The take once it has recorded `n` frame sets."""

    def grown() -> dict[str, Any]:
        t: dict[str, Any] = http.get(f"/api/v1/recordings/{take_id}").json()
        return t if t["frames"] >= n else {}  # {}: not yet

    return wait_until(grown, timeout_s, f"take {take_id} reaching {n} frames", poll_s=0.2)


@contextmanager
def small_tmpfs(mnt: Path, size: str = "4m") -> Iterator[Path]:
    """A tmpfs of `size` mounted at `mnt` (made here), unmounted after; the test is skipped, saying why, where
    mounting is not allowed (not root, a container)."""
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a {size} tmpfs here (needs root outside a container): {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30, check=False)
