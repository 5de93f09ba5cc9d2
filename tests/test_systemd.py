"""The systemd unit passes `systemd-analyze verify` with no output at all, scores 2.5 or lower in
`systemd-analyze security`, its ExecStart runs under the unit's sandbox as far as this machine can build it, and
the notify protocol (READY, WATCHDOG, abstract `@` sockets) reaches a socket like systemd's. The e2e test checks
READY/WATCHDOG from a real `mvcap run` outside the sandbox.

`systemd-analyze verify` checks that ExecStart exists, so the test copies the unit with ExecStart pointed at
this venv's `mvcap` (the shipped unit points at /opt/mvcap/.venv/bin/mvcap, the install path).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import grp
import os
import pwd
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from appliance import sdnotify
from bench.harness import free_port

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


def unit_settings(text: str) -> dict[str, list[str]]:
    """Every `Key=value` of the unit, in order (a key may repeat: DeviceAllow=, SystemCallFilter=)."""
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        if "=" in line and not line.startswith(("#", "[")):
            key, value = line.split("=", 1)
            out.setdefault(key, []).append(value)
    return out


def test_unit_has_the_appliance_settings() -> None:
    multi = unit_settings(UNIT.read_text())
    lines = {key: values[-1] for key, values in multi.items()}
    assert lines["Type"] == "notify"
    assert lines["Restart"] == "on-failure"
    assert int(lines["WatchdogSec"]) > 0
    assert lines["NoNewPrivileges"] == "yes"
    assert lines["ProtectSystem"] == "strict"
    assert lines["ReadWritePaths"] == "/var/lib/mvcap"  # only the recordings (state) folder
    assert lines["StateDirectory"] == "mvcap"
    assert set(lines["SupplementaryGroups"].split()) == {"video", "dialout"}
    assert lines["ExecStart"].startswith(INSTALL_EXEC + " run")
    # the hardening of issue 11
    assert lines["CapabilityBoundingSet"] == "" and lines["AmbientCapabilities"] == ""
    assert multi["SystemCallFilter"][0] == "@system-service"
    assert lines["UMask"] == "0027"
    assert lines["ProtectProc"] == "invisible"
    assert lines["DevicePolicy"] == "closed"
    allowed = {v.split()[0] for v in multi["DeviceAllow"]}
    assert {"char-video4linux", "char-usb_device", "char-ttyACM", "char-ttyUSB", "char-ttyS"} <= allowed
    assert {"AF_INET", "AF_INET6"} <= set(lines["RestrictAddressFamilies"].split())  # the API, GigE cameras
    assert "MemoryDenyWriteExecute" not in lines  # a JIT needs W+X pages (see the unit's comment)


@needs_analyze
def test_exposure_score_is_at_most_2_5(tmp_path: Path) -> None:
    r = subprocess.run(
        ["systemd-analyze", "security", "--offline=true", "--no-pager", str(unit_for_here(tmp_path))],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        check=False,
    )
    m = re.search(r"Overall exposure level for mvcap\.service: (\d+\.\d+) (\w+)", r.stdout)
    assert m, r.stdout + r.stderr
    assert float(m.group(1)) <= 2.5, r.stdout


# -- ExecStart under the unit's sandbox ---------------------------------------------------------------------
_GROUP_HEADER = re.compile(r"^(@[\w-]+)$")


def syscall_groups() -> dict[str, list[str]]:
    """systemd's own system-call groups, from `systemd-analyze syscall-filter` (members: names or @groups)."""
    out = subprocess.run(
        ["systemd-analyze", "syscall-filter", "--no-pager"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    groups: dict[str, list[str]] = {}
    current: list[str] | None = None
    for line in out.splitlines():
        if m := _GROUP_HEADER.match(line):
            current = groups.setdefault(m.group(1), [])
        elif current is not None and line.startswith("    ") and not line.strip().startswith("#"):
            current.append(line.strip())
        elif not line.strip():
            current = None
    return groups


def expand(name: str, groups: dict[str, list[str]]) -> set[str]:
    if not name.startswith("@"):
        return {name}
    return set().union(*(expand(member, groups) for member in groups[name]))


def unit_syscalls(filters: list[str]) -> set[str]:
    """The allowed set SystemCallFilter= lines give: the first (an allow list) minus every later `~` list."""
    groups = syscall_groups()
    allowed = set().union(*(expand(n, groups) for n in filters[0].split()))
    for line in filters[1:]:
        assert line.startswith("~"), "the test models an allow list followed by deny lists"
        allowed -= set().union(*(expand(n, groups) for n in line[1:].split()))
    return allowed


# Run in the sandboxed child just before exec: load the seccomp filter the unit's SystemCallFilter=,
# SystemCallErrorNumber=, SystemCallArchitectures=native and RestrictAddressFamilies= make (as systemd does, with
# libseccomp), set UMask=, then exec ExecStart. argv: libseccomp, the allowed system calls (comma-separated), the
# address families, the umask (octal), the command.
SECCOMP_SHIM = """
import ctypes, os, socket, sys
lib = ctypes.CDLL(sys.argv[1])
lib.seccomp_init.restype = ctypes.c_void_p
lib.seccomp_init.argtypes = [ctypes.c_uint32]
lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint, ctypes.c_void_p]
lib.seccomp_load.argtypes = [ctypes.c_void_p]
class Cmp(ctypes.Structure):
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int), ("a", ctypes.c_uint64), ("b", ctypes.c_uint64)]
ALLOW, DENY_EPERM, EQ = 0x7FFF0000, 0x00050001, 4  # SCMP_ACT_ALLOW, SCMP_ACT_ERRNO(EPERM), SCMP_CMP_EQ
ctx = lib.seccomp_init(DENY_EPERM)  # only the native architecture: another ABI is killed
sock_nr = lib.seccomp_syscall_resolve_name(b"socket")
for name in sys.argv[2].split(","):
    nr = lib.seccomp_syscall_resolve_name(name.encode())
    if nr >= 0 and nr != sock_nr:
        assert lib.seccomp_rule_add_array(ctx, ALLOW, nr, 0, None) == 0, name
for family in sys.argv[3].split():
    cmp = Cmp(0, EQ, getattr(socket, family), 0)
    assert lib.seccomp_rule_add_array(ctx, ALLOW, sock_nr, 1, ctypes.byref(cmp)) == 0, family
assert lib.seccomp_load(ctx) == 0
os.umask(int(sys.argv[4], 8))
os.execv(sys.argv[5], sys.argv[5:])
"""

# Run as root in a new mount namespace: ProtectHome= (/root and /home become empty; the Python install is bound back
# when it lives there, as on this machine), ReadWritePaths= (the state folder stays writable), ProtectSystem=strict
# (every other writable mount becomes read-only, /dev /proc /sys excepted) and ProtectProc=invisible (a procfs
# with hidepid=invisible); then exec the rest ("$@") with the unit's user, groups and capabilities.
MOUNT_SCRIPT = r"""
set -e
state=$1; python=$2; shift 2
mount --make-rprivate /
stash=$(dirname "$state")/python
mkdir "$stash"
mount --bind "$python" "$stash"
for home in /root /home; do
  [ -d "$home" ] && mount -t tmpfs -o mode=0755,size=1m tmpfs "$home"
done
mkdir -p "$python"
mount --bind "$stash" "$python"
umount "$stash"
mount --bind "$state" "$state"
awk '$6 ~ /^rw/ {print $5}' /proc/self/mountinfo | sort -u | while read -r m; do
  case "$m" in /dev|/dev/*|/proc|/proc/*|/sys|/sys/*|"$state") continue;; esac
  mount -o remount,bind,ro "$m"
done
mount -t proc -o hidepid=invisible proc /proc
exec "$@"
"""


def can_sandbox() -> str | None:
    """Why the sandbox cannot be built here, or None."""
    if os.geteuid() != 0:
        return "needs root to switch users and make a mount namespace"
    if not (shutil.which("unshare") and shutil.which("setpriv") and shutil.which("systemd-analyze")):
        return "needs util-linux unshare and setpriv, and systemd-analyze"
    if ctypes.util.find_library("seccomp") is None:
        return "needs libseccomp"
    probe = subprocess.run(
        ["unshare", "--mount", "sh", "-c", "mount -t proc -o hidepid=invisible proc /proc"],
        capture_output=True,
        timeout=30,
        check=False,
    )
    if probe.returncode != 0:
        return f"cannot make a mount namespace with a hidepid procfs here: {probe.stderr.decode().strip()}"
    return None


@contextlib.contextmanager
def state_folder() -> Iterator[Path]:
    """A StateDirectory= stand-in the service user can reach (pytest's tmp_path is root's, mode 0700)."""
    base = Path(tempfile.mkdtemp(prefix="mvcap-systemd-"))
    try:
        base.chmod(0o755)
        state = base / "state"
        state.mkdir(mode=0o700)
        nobody = pwd.getpwnam("nobody")
        os.chown(state, nobody.pw_uid, nobody.pw_gid)
        yield state
    finally:
        shutil.rmtree(base, ignore_errors=True)


def status_fields(pid: int) -> dict[str, str]:
    text = Path(f"/proc/{pid}/status").read_text()
    return {k: v.strip() for k, _, v in (line.partition(":") for line in text.splitlines())}


def wait_for_message(
    sock: socket.socket, want: bytes, deadline_s: float, proc: subprocess.Popen[bytes], log: Path
) -> bytes:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        exited = proc.poll() is not None
        with contextlib.suppress(TimeoutError):
            msg = sock.recv(4096)
            if want in msg:
                return msg
            continue
        assert not exited, f"mvcap run exited {proc.returncode}: {log.read_text(errors='replace')}"
    raise AssertionError(f"no {want!r} from the service within {deadline_s} s")


@pytest.mark.slow
def test_exec_start_runs_under_the_units_sandbox(tmp_path: Path) -> None:
    """The unit's ExecStart, under what this machine can build of the unit's sandbox, comes up, says READY=1,
    pings the watchdog, serves /api/v1/health, records a take whose files are 0640 in a 0750 folder, and exits 0
    on SIGTERM.

    Exercised: User= (nobody stands in for DynamicUser=), SupplementaryGroups=, NoNewPrivileges=,
    CapabilityBoundingSet= and AmbientCapabilities= (setpriv), UMask=0027, SystemCallFilter=,
    SystemCallErrorNumber= and SystemCallArchitectures=native (the same libseccomp filter systemd would load,
    built from `systemd-analyze syscall-filter`), RestrictAddressFamilies= (seccomp on socket()),
    ProtectSystem=strict with ReadWritePaths= (every other mount read-only; stricter than PrivateTmp=, since /tmp
    is read-only too), ProtectProc=invisible (a hidepid=invisible procfs), Nice=, Type=notify and WatchdogSec=
    (an abstract notify socket like systemd's, $WATCHDOG_USEC) and $STATE_DIRECTORY.

    Not exercised, because systemd is not PID 1 here and there are no cameras: DevicePolicy=/DeviceAllow= (a
    cgroup device program that only systemd installs), RestrictNamespaces=, LockPersonality=,
    RestrictRealtime=, RestrictSUIDSGID=, ProtectClock=, ProtectHostname=, ProtectKernel*=,
    ProtectControlGroups=, PrivateMounts= and ProtectHome= (each blocks something the service never does; the
    user has no capability, so most of it is denied here anyway), PrivateTmp='s private /tmp and
    DynamicUser='s fresh uid.
    """
    if reason := can_sandbox():
        pytest.skip(reason)
    settings = unit_settings(UNIT.read_text())
    exec_start = settings["ExecStart"][-1].split()
    assert exec_start[0] == INSTALL_EXEC
    config_arg = exec_start.index("--config") + 1
    mvcap = Path(sys.executable).with_name("mvcap")
    syscalls = unit_syscalls(settings["SystemCallFilter"])
    families = settings["RestrictAddressFamilies"][-1]
    groups = [str(grp.getgrnam(g).gr_gid) for g in settings["SupplementaryGroups"][-1].split()]
    port = free_port()
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify_name = f"mvcap-sandbox-{os.getpid()}-{port}"
    notify.bind("\0" + notify_name)
    notify.settimeout(0.5)
    with state_folder() as state, notify:
        config = state.parent / "mvcap.toml"
        config.write_text(
            'schema_version = 1\nrig = "paper"\nscene = "walk"\n[capture]\nfps_hz = 30.0\n'
            f'[recording]\nmin_free_mb = 1.0\n[server]\nhost = "127.0.0.1"\nport = {port}\n'
            + "".join(f'[[cameras]]\nurl = "mock://paper/{i}"\n' for i in range(4))
        )
        config.chmod(0o644)
        command = [str(mvcap), *exec_start[1:config_arg], str(config), *exec_start[config_arg + 1 :]]
        env = {
            "PATH": "/usr/local/bin:/usr/bin:/bin",
            "HOME": "/",
            "LANG": "C.UTF-8",
            "STATE_DIRECTORY": str(state),
            "NOTIFY_SOCKET": "@" + notify_name,
            "WATCHDOG_USEC": "2000000",
            **dict(e.split("=", 1) for e in settings["Environment"]),
        }
        log_path = tmp_path / "mvcap-run.log"
        with log_path.open("wb") as log:
            proc = subprocess.Popen(
                ["unshare", "--mount", "sh", "-c", MOUNT_SCRIPT, "sh", str(state), sys.base_prefix,
                 "nice", "-n", settings["Nice"][-1],
                 "setpriv", "--reuid=nobody", "--regid=nogroup", f"--groups={','.join(groups)}",
                 "--no-new-privs", "--bounding-set=-all", "--inh-caps=-all", "--",
                 sys.executable, "-c", SECCOMP_SHIM, ctypes.util.find_library("seccomp") or "",
                 ",".join(sorted(syscalls)), families, settings["UMask"][-1], *command],
                stdout=log, stderr=subprocess.STDOUT, env=env, cwd="/",
            )  # fmt: skip
            try:
                # READY=1 follows the cameras' first attempts (on a loaded machine some are still opening)
                assert b"cameras connected" in wait_for_message(notify, b"READY=1", 90, proc, log_path)
                wait_for_message(notify, b"WATCHDOG=1", 10, proc, log_path)
                st = status_fields(
                    proc.pid
                )  # unshare, sh, nice, setpriv and the shim all exec'd: this is mvcap
                assert (
                    st["Uid"].split()[0] == "65534" and st["CapBnd"] == "0" * 16 and st["CapEff"] == "0" * 16
                )
                assert st["NoNewPrivs"] == "1" and st["Seccomp"] == "2"
                assert set(st["Groups"].split()) >= set(groups)
                base = f"http://127.0.0.1:{port}/api/v1"
                assert httpx.get(f"{base}/health", timeout=10).status_code == 200
                r = httpx.post(f"{base}/recordings", json={"name": "sandbox"}, timeout=10)
                assert r.status_code == 201, r.text
                take_id = r.json()["id"]
                end = time.monotonic() + 60
                while httpx.get(f"{base}/recordings/{take_id}", timeout=10).json()["frames"] < 10:
                    assert time.monotonic() < end, "the take recorded no frames"
                    time.sleep(0.2)
                assert httpx.post(f"{base}/recordings/{take_id}/stop", json={}, timeout=10).status_code == 200
                proc.send_signal(signal.SIGTERM)
                wait_for_message(notify, b"STOPPING=1", 10, proc, log_path)
                # uvicorn re-raises SIGTERM once shut down; systemd counts that death as a clean stop
                assert proc.wait(timeout=int(settings["TimeoutStopSec"][-1])) in (0, -signal.SIGTERM)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(10)
        output = log_path.read_text(errors="replace")
        assert "Traceback" not in output, output
        folder = state / "recordings"
        assert stat.S_IMODE(folder.stat().st_mode) == 0o750, output
        files = sorted(folder.iterdir())
        assert {p.suffix for p in files} >= {".mcap", ".json"}, files
        for p in files:
            assert stat.S_IMODE(p.stat().st_mode) == 0o640, p
            assert p.stat().st_uid == pwd.getpwnam("nobody").pw_uid
        assert sorted(p.name for p in state.parent.iterdir()) == ["mvcap.toml", "python", "state"]
        assert sorted(p.name for p in state.iterdir()) == ["recordings"]  # it wrote nothing else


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
    pipe = Pipeline(asm, tracker, lambda live: None, detector=lambda i, f, k: None)  # type: ignore[arg-type, return-value]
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
