"""A real `mvcap run` on a port: the one harness that the live bench and the end-to-end tests start it with.

Owns `MvcapRun`: the `mvcap` console script (else `python -m cli`) started as a subprocess with a config file,
its stdout and stderr in a log file (a pipe nobody reads would block the server once full), its URL read from
the line it prints once the socket listens, `/api/v1/status`, and stopping it (SIGTERM, then SIGKILL).
NOT here: what is measured or asserted against it (`bench.live`, `tests/test_e2e.py`).
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mvcap.errors import MvcapError

URL_RE = re.compile(r"serving (\d+) cameras on (http://[^\s/]+)/")
STARTUP_TIMEOUT_S = 90.0
POLL_S = 0.05


class ServerStartError(MvcapError):
    """`mvcap run` exited or did not serve within the start-up timeout."""


def mvcap_command() -> list[str]:
    """The `mvcap` console script beside this interpreter, else `python -m cli`."""
    script = Path(sys.executable).with_name("mvcap")
    return [str(script)] if script.exists() else [sys.executable, "-m", "cli"]


def stop_process(proc: subprocess.Popen[Any], timeout_s: float) -> int | None:
    """SIGTERM (a take is finalised), then SIGKILL after `timeout_s`; the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _may_raise_priority() -> bool:
    """Whether this process may lower a child's niceness below 0 (root, or CAP_SYS_NICE in its effective set)."""
    if os.geteuid() == 0:
        return True
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) & (1 << 23))  # CAP_SYS_NICE
    except OSError:
        pass
    return False


class MvcapRun:
    """`mvcap run --config FILE [--port P]` as a subprocess; `url` (http://host:port, no slash) once it listens.

    As a context manager it kills the process on exit if it still runs (a test's cleanup); `stop()` ends it
    the way systemd does (SIGTERM, the take finalised), with SIGKILL only after `timeout_s`."""

    def __init__(
        self,
        config_path: Path,
        log_path: Path,
        *,
        port: int | None = None,
        env: dict[str, str] | None = None,
        startup_timeout_s: float = STARTUP_TIMEOUT_S,
        nice: int = 0,
    ) -> None:
        self.log_path = log_path
        self._log_file: IO[bytes] = log_path.open("wb")
        cmd = [*mvcap_command(), "run", "--config", str(config_path)]
        if port is not None:
            cmd += ["--port", str(port)]
        # `nice`: the niceness the process starts with (and its capture nodes inherit), as a unit's Nice= sets
        # it (coreutils' nice execs the command: the same pid); below 0 it needs root or CAP_SYS_NICE
        if nice < 0 and not _may_raise_priority():
            self._log_file.close()
            raise PermissionError(f"mvcap run at niceness {nice} needs root or CAP_SYS_NICE")
        if nice:
            cmd = ["nice", "-n", str(nice), *cmd]
        self.proc = subprocess.Popen(
            cmd, stdout=self._log_file, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}
        )
        self.n_cameras = 0
        self.url = self._wait_url(startup_timeout_s)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def _wait_url(self, timeout_s: float) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = URL_RE.search(self.log_text())
            if m:
                self.n_cameras = int(m.group(1))
                return m.group(2)
            if self.proc.poll() is not None:
                self.stop()
                raise ServerStartError(
                    f"mvcap run exited {self.proc.returncode}; its log: {self.log_text()[-800:]}"
                )
            time.sleep(POLL_S)
        self.stop()
        raise ServerStartError(
            f"mvcap run did not serve within {timeout_s:.0f} s; its log ends: {self.log_text()[-800:]}"
        )

    def status(self) -> dict[str, Any]:
        """GET /api/v1/status."""
        with urllib.request.urlopen(self.url + "/api/v1/status", timeout=10) as r:
            data: dict[str, Any] = json.loads(r.read())
        return data

    def stop(self, timeout_s: float = 15.0) -> int | None:
        """SIGTERM, then SIGKILL after `timeout_s`; the exit code."""
        code = stop_process(self.proc, timeout_s)
        self._log_file.close()
        return code

    def kill(self) -> int:
        """SIGKILL if it still runs; the exit code."""
        if self.proc.poll() is None:
            self.proc.kill()
        code = self.proc.wait(timeout=20)
        self._log_file.close()
        return code

    def __enter__(self) -> MvcapRun:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.kill()
