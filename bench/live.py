"""Live part of `mvcap bench`: a real `mvcap run` subprocess, a WebSocket client, latency, drops, CPU and RSS.

Owns `live_session`: writes a temporary TOML config (8 mock cameras on the paper rig by default, or replay
cameras serving pre-rendered frames from memory, on a preset or a rig JSON, walk scene, the given frame rate,
port 0, recordings in the work folder), starts `mvcap run` (`bench.harness.MvcapRun`), times it to the first
fused frame set, connects one client to `/api/v1/live`, and, after a warm-up, measures for a fixed window:
latency percentiles from the timestamps the appliance puts in every message (`timestamps_ns`: exposure, grab =
last frame of the set arrived, detected, fused, sent) and the client's own receive time (same monotonic clock, same host), dropped
frame sets (`/api/v1/status`: fusion-queue drops and sets too old to fuse, incomplete sets, camera drops, and the
frames the client never saw), the server's CPU (/proc/PID/stat) and RSS (/proc/PID/status). With
`LiveSetup.qtm_rt`, a Qualisys client (`qtm-rt` 3.1.0, `QtmClient`) streams 3D and 6D from the appliance's
`[qtm_rt]` server beside the WebSocket client, in a process of its own: its receive times, joined by frame
number with the WebSocket's stamps, give the QTM stream's latency and its latency added over the WebSocket, and
the frames it missed; the server's log gives the CPU time it spent packing and writing each QTM frame.
Optionally keeps running to sample RSS for the memory check. `cpu_hogs` saturates the machine for the overload run. NOT here:
offline figures (`bench.offline`), starting and stopping the server (`bench.harness`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from bench.harness import MvcapRun
from mvcap.errors import MvcapError

log = logging.getLogger(__name__)

CLK_TCK = os.sysconf("SC_CLK_TCK")


class LiveBenchError(MvcapError):
    """The appliance under test started but could not be measured (its WebSocket refused the client)."""


Source = Literal["mock", "replay"]
"""What the cameras of a live run are: `mock` renders every frame (the default `mvcap run`), `replay` serves
frames rendered at open from memory (`drivers.replay`), so the run measures the pipeline, not the renderer."""


def config_toml(
    fps: float,
    recordings: Path,
    n_cameras: int = 8,
    source: Source = "mock",
    rig: str = "paper",
    replay_frames: int = 48,
    qtm_rt_port: int | None = None,
) -> str:
    """A complete config: n mock (or replay) cameras on `rig` (a preset or a rig JSON path) at `fps`, any free
    port, capture on start; the QTM RT server on `qtm_rt_port` (no discovery) when given."""
    if source == "mock":
        cams = "\n".join(f'[[cameras]]\nurl = "mock://{rig}/{i}"' for i in range(n_cameras))
    else:
        cams = "\n".join(
            f'[[cameras]]\nurl = "replay://mock/{rig}/{i}"\n[cameras.options]\nframes = {replay_frames}'
            for i in range(n_cameras)
        )
    return (
        "schema_version = 1\n"
        f"rig = {json.dumps(rig)}\n"
        'scene = "walk"\n'
        "seed = 0\n\n"
        f"[capture]\nfps_hz = {fps:.1f}\nautostart = true\n\n"
        f"[recording]\nfolder = {json.dumps(str(recordings))}\nmin_free_mb = 0.0\n\n"
        '[server]\nhost = "127.0.0.1"\nport = 0\n\n'
        + (f"[qtm_rt]\nport = {qtm_rt_port}\ndiscovery = false\n\n" if qtm_rt_port is not None else "")
        + f"{cams}\n"
    )


# -- /proc -------------------------------------------------------------------------------------------------
def cpu_ticks(pid: int) -> int:
    """utime + stime of a process, in clock ticks."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2 :].split()
    return int(fields[11]) + int(fields[12])


def child_pids(pid: int) -> list[int]:
    """Direct children of a process (the capture node of `mvcap run`), from /proc."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:  # the process ended meanwhile
            continue
        if int(text[text.rindex(")") + 2 :].split()[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _children_ticks(pids: Sequence[int]) -> int:
    total = 0
    for p in pids:
        with contextlib.suppress(OSError):
            total += cpu_ticks(p)
    return total


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def percentiles_ms(values_ns: Sequence[int] | NDArray[np.int64]) -> dict[str, float]:
    """p50, p90, p99, p99.9 and max of nanosecond values, in ms."""
    if len(values_ns) == 0:
        return {
            "n": 0,
            "p50": float("nan"),
            "p90": float("nan"),
            "p99": float("nan"),
            "p999": float("nan"),
            "max": float("nan"),
        }
    a = np.asarray(values_ns, dtype=np.float64) / 1e6
    p50, p90, p99, p999 = np.percentile(a, [50, 90, 99, 99.9])
    return {
        "n": int(a.size),
        "p50": round(float(p50), 3),
        "p90": round(float(p90), 3),
        "p99": round(float(p99), 3),
        "p999": round(float(p999), 3),
        "max": round(float(a.max()), 3),
    }


# -- the client --------------------------------------------------------------------------------------------
@dataclass
class _Received:
    recording: bool = False
    frames: list[int] = field(default_factory=list)
    stamps: list[tuple[int, int, int, int, int, int]] = field(default_factory=list)
    # exposure, grab, detected, fused, sent, received
    total: int = 0
    error: str | None = None


class LiveClient(threading.Thread):
    """One WebSocket client on /api/v1/live; keeps the stamps of messages received while `recording`."""

    def __init__(self, ws_url: str) -> None:
        super().__init__(name="bench-ws", daemon=True)
        self.ws_url = ws_url
        self.got = _Received()
        self.connected = threading.Event()
        self._stop_event = threading.Event()

    def stop(self) -> None:
        self._stop_event.set()

    def run(self) -> None:
        from websockets.sync.client import connect

        try:
            with connect(self.ws_url, max_size=None, open_timeout=10) as ws:
                self.connected.set()
                while not self._stop_event.is_set():
                    try:
                        text = ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    now = time.monotonic_ns()
                    self.got.total += 1
                    if self.got.recording:
                        self._keep(str(text), now)
        except Exception as err:  # reported in the result; the server may have died
            self.got.error = f"{type(err).__name__}: {err}"
            self.connected.set()

    def _keep(self, text: str, now_ns: int) -> None:
        msg = json.loads(text)
        ts = msg.get("timestamps_ns", {})
        self.got.frames.append(int(msg.get("frame", -1)))
        self.got.stamps.append(
            (
                int(ts.get("exposure", 0)),
                int(ts.get("grab", 0)),
                int(ts.get("detected", 0)),
                int(ts.get("fused", 0)),
                int(ts.get("sent", 0)),
                now_ns,
            )
        )


class QtmClient:
    """The Qualisys client `qtm-rt` 3.1.0 streaming every frame's 3D and 6D from the appliance's QTM RT server,
    in a process of its own (`python -m bench.qtm_rt_stream --client PORT`), with a paired WebSocket client on
    `ws_url` in the same event loop (a wait for a core delays both receipts alike). CLOCK_MONOTONIC is
    system-wide, so its receive times also compare with the bench's own WebSocket client's. Keeps (frame number,
    receive time) of the frames received while `recording`; `finish()` ends the process and collects them."""

    def __init__(self, port: int, ws_url: str | None = None) -> None:
        self.port = port
        self.ws_url = ws_url  # the paired WebSocket client, in the qtm-rt client's event loop
        self.frames: list[tuple[int, int]] = []  # (frame number, monotonic ns when qtm-rt handed it over)
        self.ws_frames: list[tuple[int, int]] = []  # the paired client's (frame number, monotonic ns)
        self.total = 0
        self.cpu_us_per_frame: float | None = None  # the client process's CPU time per frame streamed
        self.error: str | None = None
        self.connected = threading.Event()
        self._windows: list[list[int]] = []  # [on, off] monotonic ns of each recording span
        self._result: dict[str, Any] | None = None
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None

    @property
    def recording(self) -> bool:
        return bool(self._windows) and len(self._windows[-1]) == 1

    @recording.setter
    def recording(self, on: bool) -> None:
        now = time.monotonic_ns()
        if on and not self.recording:
            self._windows.append([now])
        elif not on and self.recording:
            self._windows[-1].append(now)

    def start(self) -> None:
        cmd = [sys.executable, "-m", "bench.qtm_rt_stream", "--client", str(self.port)]
        if self.ws_url is not None:
            cmd += ["--ws", self.ws_url]
        root = Path(__file__).resolve().parent.parent  # the checkout bench/ sits in
        self._proc = subprocess.Popen(
            cmd, cwd=root, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1
        )
        self._reader = threading.Thread(target=self._read, name="bench-qtm", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        for line in self._proc.stdout:
            if line.startswith("ready"):
                self.connected.set()
            elif line.startswith("error"):
                self.error = line[len("error ") :].strip()
            elif line.startswith("{"):
                self._result = json.loads(line)
        if self.error is None and self._result is None:
            self.error = f"the qtm-rt client process exited ({self._proc.wait()}) without a result"
        self.connected.set()

    def stop(self) -> None:
        proc = self._proc
        if proc is not None and proc.stdin is not None and not proc.stdin.closed:
            with contextlib.suppress(OSError):
                proc.stdin.write("stop\n")
                proc.stdin.close()

    def join(self, timeout_s: float = 10.0) -> None:
        proc = self._proc
        if proc is None:
            return
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        if self._reader is not None:
            self._reader.join(timeout_s)

    def finish(self, timeout_s: float = 10.0) -> None:
        """Stop the client process and keep the frames received inside the recording spans."""
        self.recording = False
        self.stop()
        self.join(timeout_s)
        res = self._result or {}
        got = [(int(f), int(t)) for f, t in res.get("frames", [])]
        self.frames = [(f, t) for f, t in got if any(w[0] <= t <= w[-1] for w in self._windows)]
        ws = [(int(f), int(t)) for f, t in res.get("ws_frames", [])]
        self.ws_frames = [(f, t) for f, t in ws if any(w[0] <= t <= w[-1] for w in self._windows)]
        self.total = int(res.get("total", 0))
        if self.total:
            self.cpu_us_per_frame = round(int(res.get("cpu_ns", 0)) / self.total / 1e3, 1)


_QTM_CPU_RE = re.compile(
    r"qtm-rt: client \d+ streamed .*took p50 ([\d.]+) µs, p99 ([\d.]+) µs CPU \(last (\d+)"
)


def qtm_server_cpu_us(server: MvcapRun, timeout_s: float = 5.0) -> dict[str, float] | None:
    """The CPU time the server's pipeline thread spent packing and writing a frame to its QTM clients (p50,
    p99 µs over its last frames), from the line `outputs.qtm_rt` logs when a client stops streaming."""
    end = time.monotonic() + timeout_s
    while True:
        found = _QTM_CPU_RE.findall(server.log_text())
        if found or time.monotonic() >= end:
            break
        time.sleep(0.1)
    if not found:
        return None
    p50, p99, n = found[-1]
    return {"p50": float(p50), "p99": float(p99), "frames": int(n)}


def free_tcp_port() -> int:
    """A TCP port free on 127.0.0.1 now (for a server whose port the bench must know before it starts)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _added_ms(a_ns: NDArray[np.int64]) -> dict[str, float]:
    return {
        "p50": round(float(np.percentile(a_ns, 50)) / 1e6, 3),
        "p99": round(float(np.percentile(a_ns, 99)) / 1e6, 3),
        "max": round(float(a_ns.max()) / 1e6, 3),
    }


def qtm_stream_result(
    qtm: Sequence[tuple[int, int]],
    ws_frames: Sequence[int],
    ws_stamps: Sequence[tuple[int, ...]],
    paired_ws: Sequence[tuple[int, int]] = (),
) -> dict[str, Any]:
    """The QTM stream against the WebSocket over one window, frame by frame: latency from the frame set
    complete (the WebSocket message's grab stamp) to qtm-rt's receipt, latency added over the WebSocket
    (qtm-rt's receipt − the paired WebSocket client's, in qtm-rt's process; without one, − the bench's client's),
    the same against the bench's client (`added_over_separate_ws_ms`), and the frames one client had and the
    other did not (within the span both were recording)."""
    ws = {f: st for f, st in zip(ws_frames, ws_stamps, strict=True)}
    got = dict(qtm)
    both = sorted(set(got) & set(ws))
    if not both:
        return {"frames": len(got), "error": "no frame reached both clients"}
    lo, hi = max(min(got), min(ws)), min(max(got), max(ws))
    grab = np.array([ws[f][1] for f in both], dtype=np.int64)
    ws_recv = np.array([ws[f][5] for f in both], dtype=np.int64)
    qtm_recv = np.array([got[f] for f in both], dtype=np.int64)
    separate = qtm_recv - ws_recv
    paired = dict(paired_ws)
    pair = sorted(set(got) & set(paired))
    added = np.array([got[f] - paired[f] for f in pair], dtype=np.int64) if pair else separate
    return {
        "latency_definition": "frame set complete (its last frame grabbed) → qtm-rt's on_packet",
        "frames": len(got),
        "frames_compared": len(both),
        "set_complete_to_qtm_received": percentiles_ms(qtm_recv - grab),
        "set_complete_to_ws_received": percentiles_ms(ws_recv - grab),
        "added_definition": (
            "qtm-rt's receipt − a WebSocket client's on the same event loop, per frame"
            if pair
            else "qtm-rt's receipt − the bench's WebSocket client's (another process), per frame"
        ),
        "added_over_ws_ms": _added_ms(added),
        "added_frames_compared": len(pair) if pair else len(both),
        "added_over_separate_ws_ms": _added_ms(separate),
        "missing_vs_ws": sum(1 for f in ws if lo <= f <= hi and f not in got),
        "extra_vs_ws": sum(1 for f in got if lo <= f <= hi and f not in ws),
        "frame_number_gaps": int(max(got) - min(got) + 1 - len(got)),
    }


def _drops(st: dict[str, Any]) -> dict[str, int]:
    cap = st.get("capture", {})
    return {
        "sets": int(cap.get("sets", 0)),
        "dropped_sets": int(cap.get("dropped_sets", 0)),
        "incomplete_sets": int(cap.get("incomplete_sets", 0)),
        "camera_drops": sum(int(c.get("drops", 0)) for c in st.get("cameras", [])),
        "fused": int(st.get("pipeline", {}).get("fused", 0)),
        "errors": int(st.get("pipeline", {}).get("errors", 0)),
        "stale": int(st.get("pipeline", {}).get("stale_sets", 0)),
    }


def _latency(stamps: list[tuple[int, int, int, int, int, int]]) -> dict[str, dict[str, float]]:
    a = np.asarray(stamps, dtype=np.int64).reshape(-1, 6)
    exp, grab, det, fused, sent, recv = (a[:, i] for i in range(6))
    return {
        "set_complete_to_sent": percentiles_ms(sent - grab),
        "exposure_to_sent": percentiles_ms(sent - exp),
        "set_complete_to_fused": percentiles_ms(fused - grab),
        "detected_to_fused": percentiles_ms(fused - det),
        "fused_to_sent": percentiles_ms(sent - fused),
        "sent_to_received": percentiles_ms(recv - sent),
        "exposure_to_received": percentiles_ms(recv - exp),
    }


def _window(
    server: MvcapRun, client: LiveClient, seconds: float, fps: float, qtm: QtmClient | None = None
) -> dict[str, Any]:
    """Measure for `seconds` with the client(s) recording; deltas of the status counters over the window."""
    pid = server.proc.pid
    nodes = child_pids(pid)
    nodes += [g for c in nodes for g in child_pids(c)]  # the capture nodes are children of their fork server
    node0 = _children_ticks(nodes)
    st0, ticks0, t0, rss0 = server.status(), cpu_ticks(pid), time.monotonic(), rss_mb(pid)
    client.got.recording = True
    if qtm is not None:
        qtm.recording = True
    time.sleep(seconds)
    client.got.recording = False
    if qtm is not None:
        qtm.recording = False
    st1, ticks1, t1, rss1 = server.status(), cpu_ticks(pid), time.monotonic(), rss_mb(pid)
    node1 = _children_ticks(nodes)
    d0, d1 = _drops(st0), _drops(st1)
    delta = {k: d1[k] - d0[k] for k in d0}
    wall = t1 - t0
    frames = client.got.frames
    unseen = (max(frames) - min(frames) + 1 - len(set(frames))) if frames else 0
    expected = fps * wall
    dropped = delta["dropped_sets"] + delta["stale"]  # from the fusion queue, or too old when their turn came
    latency = _latency(client.got.stamps)
    headline = latency["set_complete_to_sent"]
    qtm_result = None
    if qtm is not None:  # the qtm-rt process ends here: its frames, then the server's CPU line
        qtm.finish()
        if qtm.error:
            raise LiveBenchError(f"qtm-rt client failed: {qtm.error}")
        qtm_result = qtm_stream_result(qtm.frames, frames, client.got.stamps, qtm.ws_frames)
        qtm_result["client_cpu_us_per_frame"] = qtm.cpu_us_per_frame
        qtm_result["server_pack_write_cpu_us"] = qtm_server_cpu_us(server)
    return {
        "qtm_rt": qtm_result,
        "latency_definition": "frame set complete (its last frame grabbed) → WebSocket message serialised to send",
        "p50_ms": headline["p50"],
        "p99_ms": headline["p99"],
        "p999_ms": headline["p999"],
        "max_ms": headline["max"],
        "seconds": round(wall, 2),
        "messages": len(frames),
        "latency_ms": latency,
        "fused_per_s": round(delta["fused"] / wall, 1),
        "dropped": dropped,
        "dropped_percent": round(100.0 * dropped / max(expected, 1.0), 2),
        "counters": delta,
        "frames_not_received_by_client": unseen,
        "server_cpu_percent": round(100.0 * (ticks1 - ticks0) / CLK_TCK / wall, 1),
        "node_cpu_percent": round(100.0 * (node1 - node0) / CLK_TCK / wall, 1),
        "rss_window_start_mb": round(rss0, 1),
        "rss_window_end_mb": round(rss1, 1),
        "status_latency_ms": st1.get("latency_ms"),
        "status_bottleneck": st1.get("bottleneck"),
        "status_cpu": st1.get("cpu"),
    }


def _memory(server: MvcapRun, minutes: float, sample_s: float, fps: float) -> dict[str, Any]:
    """Sample the server's RSS for `minutes` with the client attached; fit the slope after a 20 % warm-up."""
    pid = server.proc.pid
    t0 = time.monotonic()
    end = t0 + minutes * 60
    samples: list[tuple[float, float]] = []
    while True:
        samples.append((time.monotonic() - t0, rss_mb(pid)))
        if time.monotonic() >= end or server.proc.poll() is not None:
            break
        time.sleep(min(sample_s, max(end - time.monotonic(), 0.0)))
    t = np.array([s[0] for s in samples]) / 60
    r = np.array([s[1] for s in samples])
    keep = t >= 0.2 * t[-1]
    slope = float(np.polyfit(t[keep], r[keep], 1)[0]) if keep.sum() >= 2 and np.ptp(t[keep]) > 0 else 0.0
    growth = slope * float(np.ptp(t[keep])) if keep.sum() >= 2 else 0.0
    limit = max(2.0, 0.01 * float(r[0]))
    return {
        "fps": fps,
        "minutes": round(float(t[-1]), 3),
        "samples": len(samples),
        "rss_start_mb": round(float(r[0]), 1),
        "rss_end_mb": round(float(r[-1]), 1),
        "rss_max_mb": round(float(r.max()), 1),
        "slope_mb_per_min": round(slope, 4),
        "growth_after_warmup_mb": round(growth, 2),
        "flat": bool(abs(growth) <= limit),
        "criterion": f"flat = fitted growth over the last 80 % of the run ≤ {limit:.1f} MB (max(2 MB, 1 % of RSS))",
        "rss_mb_series": [[round(a * 60, 1), round(b, 1)] for a, b in samples],
    }


def unit_nice(unit: Path | None = None) -> int:
    """The `Nice=` of the appliance's systemd unit (systemd/mvcap.service), 0 when it sets none."""
    unit = unit or Path(__file__).resolve().parents[1] / "systemd" / "mvcap.service"
    for line in unit.read_text(encoding="utf-8").splitlines():
        if line.startswith("Nice="):
            return int(line.split("=", 1)[1])
    return 0


@contextlib.contextmanager
def cpu_hogs(n: int, seconds: float) -> Iterator[list[subprocess.Popen[bytes]]]:
    """`n` child processes that each keep one core busy (a Python busy loop) for at most `seconds`: the "machine
    saturated by another process" of the overload run. They end by themselves at their deadline and are killed
    on exit."""
    code = f"import time\nend = time.monotonic() + {seconds:.3f}\nwhile time.monotonic() < end:\n    pass\n"
    hogs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(n)]
    try:
        yield hogs
    finally:
        for h in hogs:
            if h.poll() is None:
                h.kill()
        for h in hogs:
            h.wait(10)


def _first_fused_s(server: MvcapRun, t_start: float, timeout_s: float = 60.0) -> float | None:
    """Seconds from `t_start` (just before `mvcap run` was started) to the first fused frame set in its status;
    None if none came within `timeout_s`."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and server.proc.poll() is None:
        with contextlib.suppress(OSError, ValueError):
            if int(server.status().get("pipeline", {}).get("fused", 0)) > 0:
                return round(time.monotonic() - t_start, 2)
        time.sleep(0.02)
    return None


@dataclass(frozen=True)
class LiveSetup:
    """What one live run starts: its cameras (`source`, how many, on which rig) and its name for the files."""

    name: str
    source: Source = "mock"
    n_cameras: int = 8
    rig: str = "paper"
    replay_frames: int = 48
    qtm_rt: bool = False  # also run the QTM RT server and a `qtm-rt` client (`QtmClient`)
    nice: int = 0  # the niceness `mvcap run` starts with (a systemd unit's Nice=)


def live_session(
    fps: float,
    seconds: float,
    warmup_s: float,
    work_dir: Path,
    memory_minutes: float = 0.0,
    memory_sample_s: float = 10.0,
    setup: LiveSetup | None = None,
) -> dict[str, Any]:
    """Start `mvcap run` at `fps` with `setup`'s cameras (8 rendering mock cameras on the paper rig by default),
    measure one window (and optionally the memory run), stop it."""
    setup = setup or LiveSetup(f"{fps:g}")
    work_dir.mkdir(parents=True, exist_ok=True)
    cfg = work_dir / f"live_{setup.name}.toml"
    qtm_port = free_tcp_port() if setup.qtm_rt else None
    toml = config_toml(
        fps, work_dir / "recordings", setup.n_cameras, setup.source, setup.rig, setup.replay_frames, qtm_port
    )
    cfg.write_text(toml, encoding="utf-8")
    t_start = time.monotonic()
    server = MvcapRun(cfg, work_dir / f"server_{setup.name}.log", nice=setup.nice)
    client: LiveClient | None = None
    qtm: QtmClient | None = None
    try:
        pid = server.proc.pid
        out: dict[str, Any] = {
            "fps": fps,
            "cameras": setup.n_cameras,
            "source": setup.source,
            "nice": setup.nice,
            "startup_s": round(time.monotonic() - t_start, 2),
            "first_fused_s": _first_fused_s(server, t_start),
            "rss_start_mb": round(rss_mb(pid), 1),
        }
        client = LiveClient(server.url.replace("http://", "ws://") + "/api/v1/live")
        client.start()
        client.connected.wait(15)
        if client.got.error:
            raise LiveBenchError(f"WebSocket client could not connect: {client.got.error}")
        if qtm_port is not None:
            qtm = QtmClient(qtm_port, server.url.replace("http://", "ws://") + "/api/v1/live")
            qtm.start()
            qtm.connected.wait(15)
            if qtm.error:
                raise LiveBenchError(f"qtm-rt client could not stream: {qtm.error}")
        time.sleep(warmup_s)
        out.update(_window(server, client, seconds, fps, qtm))
        out["rss_end_mb"] = round(rss_mb(pid), 1)
        memory = _memory(server, memory_minutes, memory_sample_s, fps) if memory_minutes > 0 else None
        out["client_error"] = client.got.error
        if qtm is not None:
            out["qtm_client_error"] = qtm.error
        out["load_average"] = [round(x, 2) for x in os.getloadavg()]
        return {"live": out, "memory": memory}
    finally:
        if client is not None:
            client.stop()
            client.join(5)
        if qtm is not None:
            qtm.stop()
            qtm.join(5)
        code = server.stop()
        log.info("mvcap run (fps %g) exited with %s", fps, code)
