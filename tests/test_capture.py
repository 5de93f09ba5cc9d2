"""Capture threads, frame-set assembly and the bus, with a small in-test camera (no mock renderer needed).

What an operator notices: frame sets arrive in order; a dead camera does not stop the others; a camera that
fails comes back by itself and the reconnect is counted; drops are counted; a stalled reader never blocks.
"""

from __future__ import annotations

import asyncio
import os
import signal
import threading
import time
from typing import Any

import numpy as np
import pytest

from appliance.bus import Bus
from appliance.capture import CameraSpec, CapturedFrame, CaptureSystem, FrameSetAssembler
from appliance.nodes import NodeProcessOptions
from drivers.base import CameraInfo, SettingRange
from mvcap.errors import DeviceNotFoundError, DeviceTimeoutError
from mvcap.messages import Blobs2D, Frame
from tests.waiting import wait_until

PERIOD_NS = 10_000_000  # 100 Hz


class Schedule:
    """Shared clock for the fake cameras: frame k is exposed at t0 + k * period (like the mock)."""

    def __init__(self, period_ns: int = PERIOD_NS) -> None:
        self.period_ns = period_ns
        self.t0_ns = time.monotonic_ns()


class FakeCamera:
    """A CameraDevice that paces itself on the shared schedule; can be told to fail or skip frames."""

    def __init__(self, url: str, schedule: Schedule, plan: dict[str, Any]) -> None:
        self.url = url
        self.schedule = schedule
        self.plan = plan
        self.seq = 0
        self.closed = False
        self.applied: dict[str, Any] = {}
        self.k = max(0, (time.monotonic_ns() - schedule.t0_ns) // schedule.period_ns)

    @property
    def info(self) -> CameraInfo:
        return CameraInfo(self.url, "fake", "0", (8, 8))

    @property
    def setting_ranges(self) -> dict[str, SettingRange]:
        return {"exposure_us": SettingRange(1.0, 1e6, "µs"), "gain_db": SettingRange(0.0, 24.0, "dB")}

    def grab(self, timeout_s: float = 1.0) -> Frame:
        if self.plan.get("fail_grabs", 0) > 0:
            self.plan["fail_grabs"] -= 1
            time.sleep(0.002)
            raise DeviceTimeoutError(self.url, "no frame")
        if self.plan.get("hang"):
            time.sleep(min(timeout_s, 0.05))
            raise DeviceTimeoutError(self.url, "no frame")
        while self.k in self.plan.get("skip", ()):
            self.k += 1
            self.seq += 1
        t = self.schedule.t0_ns + self.k * self.schedule.period_ns
        delay = (t - time.monotonic_ns()) / 1e9
        if delay > 0:
            time.sleep(delay)
        f = Frame(0, self.seq, self.k, t, time.monotonic_ns(), np.zeros((8, 8), np.uint8))
        self.k += 1
        self.seq += 1
        return f

    def apply_settings(self, settings: dict[str, Any]) -> dict[str, Any]:
        self.applied.update(settings)
        return dict(self.applied)

    def close(self) -> None:
        self.closed = True


class FakeOpener:
    def __init__(self, plans: dict[str, dict[str, Any]]) -> None:
        self.schedule = Schedule()
        self.plans = plans
        self.opened: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, url: str, options: Any = None, context: Any = None) -> FakeCamera:
        plan = self.plans.setdefault(url, {})
        with self.lock:
            self.opened.append(url)
        if plan.get("open_failures", 0) > 0:
            plan["open_failures"] -= 1
            raise DeviceNotFoundError(url, "unplugged")
        return FakeCamera(url, self.schedule, plan)


def detector(camera: int, frame: Frame, index: int) -> Blobs2D:
    return Blobs2D(camera, index, frame.t_sensor_ns, np.zeros((0, 2)))


def system(n: int, plans: dict[str, dict[str, Any]], **kw: Any) -> tuple[CaptureSystem, FakeOpener]:
    opener = FakeOpener(plans)
    specs = [CameraSpec(f"fake://{i}", {}, {"exposure_us": 500.0}) for i in range(n)]
    kw.setdefault("deadline_ms", 150.0)  # generous: the suite runs on busy 2-core machines
    kw.setdefault("queue_size", 64)
    cs = CaptureSystem(specs, 1e9 / PERIOD_NS, opener, detector, backoff_s=0.02, backoff_max_s=0.05, **kw)
    return cs, opener


def collect(cs: CaptureSystem, n_sets: int, timeout_s: float = 10.0) -> list[Any]:
    out: list[Any] = []
    end = time.monotonic() + timeout_s
    while len(out) < n_sets and time.monotonic() < end:
        fs = cs.assembler.get(0.2)
        if fs is not None:
            out.append(fs)
    return out


def test_sets_arrive_in_order_complete_with_named_threads_and_blobs() -> None:
    cs, _ = system(4, {})
    cs.start()
    try:
        assert sorted(t.name for t in threading.enumerate() if t.name.startswith("cam:")) == [
            "cam:0",
            "cam:1",
            "cam:2",
            "cam:3",
        ]
        sets = collect(cs, 40)
    finally:
        cs.stop()
    assert len(sets) == 40
    idx = [s.index for s in sets]
    assert idx == sorted(idx)
    full = [s for s in sets[2:] if s.complete]
    assert len(full) >= 30
    s = full[-1]
    assert all(cf is not None and cf.blobs is not None and cf.blobs.frame_index == s.index for cf in s.frames)
    assert s.spread_ns == 0  # trigger-sequenced sets share the exposure stamp
    assert s.t_exposure_ns <= s.t_grab_ns <= s.t_detected_ns <= s.t_assembled_ns
    assert all(cs.metrics(i).connected for i in range(4)) is False  # stopped now
    assert cs.metrics(0).frames >= 40


def test_dead_camera_never_blocks_the_others_and_sets_say_it_is_missing() -> None:
    cs, _ = system(3, {"fake://2": {"hang": True}}, failures_before_reconnect=1000)
    cs.start()
    try:
        sets = collect(cs, 20)
    finally:
        cs.stop()
    assert len(sets) == 20
    assert all(2 in s.missing and s.stats()["complete"] is False for s in sets)
    only_2 = [s for s in sets if s.missing == (2,)]
    assert len(only_2) >= 15  # the other two cameras go on (a loaded machine may miss one now and then)
    assert all(s.stats()["cameras"] == 2 for s in only_2)


def test_failing_camera_is_reconnected_with_backoff_and_counted() -> None:
    plans = {"fake://1": {"fail_grabs": 5, "open_failures": 0}}
    cs, opener = system(2, plans, failures_before_reconnect=3)
    cs.start()
    try:
        # 3 failures → reconnect; 2 more failures tolerated; then frames flow again.
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not (
            cs.metrics(1).reconnects >= 1 and cs.metrics(1).frames > 10
        ):
            cs.assembler.get(0.05)
        m = cs.metrics(1)
        assert m.reconnects == 1
        assert m.connected
        assert m.failures == 5
        assert opener.opened.count("fake://1") == 2
        sets = collect(cs, 10)
        assert any(s.complete for s in sets)
    finally:
        cs.stop()


def test_camera_that_cannot_open_is_retried_until_it_appears() -> None:
    plans = {"fake://0": {"open_failures": 3}}
    cs, opener = system(1, plans)
    cs.start()
    try:
        assert cs.wait_first_attempts(5)
        sets = collect(cs, 5)
    finally:
        cs.stop()
    assert len(sets) == 5
    assert opener.opened.count("fake://0") == 4
    assert cs.metrics(0).failures == 3
    assert cs.metrics(0).last_error is None


def test_sequence_gaps_are_counted_as_drops_and_the_set_lacks_that_camera() -> None:
    opener = FakeOpener({"fake://1": {"skip": set(range(20, 23))}})
    cs = CaptureSystem(
        [CameraSpec(f"fake://{i}", {}, {}) for i in range(2)], 100.0, opener, detector, 150.0, 64
    )
    cs.start()
    try:
        sets = collect(cs, 60)
    finally:
        cs.stop()
    assert cs.metrics(1).drops == 3
    by_index = {s.index: s for s in sets}
    assert any(1 in by_index[k].missing for k in range(20, 23) if k in by_index)


def test_settings_are_applied_in_the_capture_thread_and_survive_reconnects() -> None:
    cs, _ = system(1, {})
    cs.start()
    try:
        assert cs.wait_first_attempts(5)
        reported = cs.apply_settings(0, {"gain_db": 6.0})
        assert reported == {"exposure_us": 500.0, "gain_db": 6.0}
    finally:
        cs.stop()
    assert cs.settings(0) == {"exposure_us": 500.0, "gain_db": 6.0}


def _cf(cam: int, seq: int, t_ns: int) -> CapturedFrame:
    f = Frame(cam, seq, -1, t_ns, t_ns, np.zeros((1, 1), np.uint8))
    return CapturedFrame(cam, f, None, t_ns)


def test_free_run_frames_are_grouped_by_time_and_stale_frames_are_late() -> None:
    asm = FrameSetAssembler(2, PERIOD_NS, 10**9, queue_size=8)
    t0 = time.monotonic_ns()
    asm.add(_cf(0, 0, t0))
    asm.add(_cf(1, 0, t0 + 1_000_000))  # 1 ms apart: same set
    asm.add(_cf(0, 1, t0 + PERIOD_NS))
    asm.add(_cf(1, 1, t0 + PERIOD_NS - 500_000))
    a, b = asm.get(0.1), asm.get(0.1)
    assert a is not None and b is not None
    assert (a.index, b.index) == (0, 1)
    assert a.complete and a.spread_ns == 1_000_000
    asm.add(_cf(0, 2, t0 + 100_000))  # older than what was emitted
    assert asm.metrics.late_frames == 1


def test_a_cameras_second_frame_for_one_trigger_is_counted_and_the_first_kept() -> None:
    asm = FrameSetAssembler(2, PERIOD_NS, 10**9, queue_size=8)
    t0 = time.monotonic_ns()
    first = Frame(0, 10, 5, t0, t0, np.zeros((1, 1), np.uint8))
    again = Frame(0, 11, 5, t0 + 1000, t0 + 1000, np.ones((1, 1), np.uint8))  # the driver repeats trigger 5
    asm.add(CapturedFrame(0, first, None, t0))
    asm.add(CapturedFrame(0, again, None, t0 + 1000))
    asm.add(CapturedFrame(1, Frame(1, 10, 5, t0, t0, np.zeros((1, 1), np.uint8)), None, t0))
    fs = asm.get(0.1)
    assert fs is not None and fs.index == 5 and fs.complete
    kept = fs.frames[0]
    assert kept is not None and kept.frame.driver_seq == 10
    assert asm.metrics.duplicate_frames == 1 and asm.metrics.late_frames == 0


def test_full_fusion_queue_drops_the_oldest_set_and_counts_it() -> None:
    asm = FrameSetAssembler(1, PERIOD_NS, 10**9, queue_size=2)
    t0 = time.monotonic_ns()
    for k in range(5):
        asm.add(_cf(0, k, t0 + k * PERIOD_NS))
    assert asm.metrics.dropped == 3
    got = [asm.get(0.01) for _ in range(3)]
    assert [g.index for g in got if g is not None] == [3, 4]


def test_bus_stalled_subscriber_never_blocks_publisher_or_others() -> None:
    bus: Bus[int] = Bus(default_maxsize=4)
    stalled = bus.subscribe()
    live = bus.subscribe(maxsize=1000)
    for i in range(500):
        bus.publish(i)
    assert stalled.dropped == 496
    assert [stalled.get_nowait() for _ in range(4)] == [496, 497, 498, 499]
    assert live.dropped == 0 and live.received == 500
    stalled.close()
    assert bus.subscriber_count == 1


def test_bus_wakes_an_asyncio_reader_from_another_thread() -> None:
    bus: Bus[str] = Bus()

    async def main() -> list[str | None]:
        sub = bus.subscribe()
        threading.Timer(0.05, bus.publish, args=("hello",)).start()
        first = await sub.get(timeout_s=5)
        second = await sub.get(timeout_s=0.05)
        sub.close()
        return [first, second]

    assert asyncio.run(main()) == ["hello", None]


def test_bus_asyncio_reader_that_fell_behind_gets_the_burst_in_order_and_close_ends_its_wait() -> None:
    bus: Bus[int] = Bus(default_maxsize=4)

    async def main() -> tuple[list[int], list[int], list[int]]:
        sub = bus.subscribe()
        for i in range(6):  # the reader was busy sending: the oldest two are dropped, the rest kept in order
            bus.publish(i)
        burst = await sub.get_all(timeout_s=5)
        threading.Timer(0.05, bus.publish, args=(6,)).start()
        woken = await sub.get_all(timeout_s=5)
        threading.Timer(0.05, sub.close).start()
        async with asyncio.timeout(5):  # no timeout of its own: only the close can end this wait
            after_close = await sub.get_all()
        return burst, woken, after_close

    assert asyncio.run(main()) == ([2, 3, 4, 5], [6], [])


@pytest.mark.parametrize("closed_first", [True, False])
def test_bus_close_releases_a_waiting_reader(closed_first: bool) -> None:
    bus: Bus[int] = Bus()
    sub = bus.subscribe()
    if closed_first:
        sub.close()
        assert sub.get_blocking(5) is None
    else:
        threading.Timer(0.05, sub.close).start()
        assert sub.get_blocking(5) is None


def _node_capture(transport: str) -> Any:
    """The capture-node class of `capture.transport`: pipes, or the cluster's node and centre over Zenoh."""
    from appliance.cluster.local import LocalCluster
    from appliance.nodes import ProcessCapture

    return LocalCluster if transport == "zenoh" else ProcessCapture


TRANSPORTS = pytest.mark.parametrize("transport", ["pipe", "zenoh"])


@pytest.mark.slow  # node processes start and are killed and restarted
@TRANSPORTS
def test_capture_node_process_delivers_blobs_previews_settings_and_survives_being_killed(
    transport: str,
) -> None:
    specs = [CameraSpec(f"mock://paper/{i}", {"fps": 30.0, "scene": "walk"}, {}) for i in range(2)]
    pc = _node_capture(transport)(
        specs, 30.0, [0, 1], {}, NodeProcessOptions(deadline_ms=100.0, queue_size=64, restart_backoff_s=0.2)
    )
    pc.start()
    try:
        assert pc.wait_first_attempts(60)
        sets = [s for s in (pc.assembler.get(5.0) for _ in range(10)) if s is not None]
        assert len(sets) == 10
        done = [s for s in sets if s.complete]
        assert done and all(
            cf is not None and cf.blobs is not None and len(cf.blobs) > 0 for cf in done[-1].frames
        )
        jpeg = pc.jpeg(1, 70)
        assert jpeg is not None and jpeg[:2] == b"\xff\xd8"
        assert pc.apply_settings(0, {"exposure_us": 700.0})["exposure_us"] == 700.0
        wait_until(lambda: pc.metrics(0).fps_hz > 0, 5.0, "camera 0 reporting its frame rate", poll_s=0.1)
        assert pc.metrics(0).connected and pc.metrics(0).fps_hz > 0

        proc = pc.node_processes[0]
        assert proc is not None
        proc.kill()  # the node dies: the supervisor restarts it, sets flow again
        wait_until(
            lambda: pc.node_restarts == 1 and pc.metrics(0).connected, 60.0, "the node restarted", poll_s=0.1
        )
        pc.assembler.clear()
        after = [s for s in (pc.assembler.get(5.0) for _ in range(5)) if s is not None]
        assert len(after) == 5
        assert pc.metrics(0).reconnects >= 1
        assert pc.settings(0)["exposure_us"] == 700.0  # settings survive the restart
    finally:
        pc.stop()
    assert not pc.running and not pc.metrics(0).connected


@pytest.mark.slow  # node processes start
@TRANSPORTS
def test_capture_nodes_that_do_not_stop_in_time_are_killed_not_waited_for(transport: str) -> None:
    """A node ignores SIGTERM (systemd signals the whole group; the parent decides): a late node must be
    SIGKILLed, so `stop` ends within its budget and leaves no node behind (R11: terminate() only waited)."""
    specs = [CameraSpec(f"mock://paper/{i}", {"fps": 30.0, "scene": "walk"}, {}) for i in range(4)]
    pc = _node_capture(transport)(
        specs, 30.0, [0, 1, 2, 3], {}, NodeProcessOptions(deadline_ms=100.0, queue_size=64, nodes=2)
    )
    pc.start()
    procs = list(pc.node_processes)
    try:
        assert pc.wait_first_attempts(60)
        for proc in procs:  # what SIGTERM to the process group does to a node: nothing
            assert proc is not None and proc.pid is not None
            os.kill(proc.pid, signal.SIGTERM)
        time.sleep(0.3)
        assert all(proc is not None and proc.is_alive() for proc in procs)
    finally:
        t0 = time.monotonic()
        pc.stop(timeout_s=0.0)  # every node is late
        took_s = time.monotonic() - t0
    assert not any(proc is not None and proc.is_alive() for proc in procs)
    assert took_s < 0.5, f"stop took {took_s:.2f} s: it waited for late nodes instead of killing them"


def _drain(pc: Any) -> None:
    """Drop the sets already assembled, as a client that starts reading now. Not `assembler.clear()`: that forgets
    which triggers were emitted, so a frame of one still on its way from the other node opens a set of its own."""
    while pc.assembler.get(0.0) is not None:
        pass


def _sets_complete(pc: Any, n: int = 5) -> bool:
    """Whether every camera is connected and the next `n` frame sets (each waited for up to 1 s) are complete."""
    if not all(pc.metrics(i).connected for i in range(len(pc.specs))):
        return False
    sets = [pc.assembler.get(1.0) for _ in range(n)]
    return all(s is not None and s.complete for s in sets)


@pytest.mark.slow  # node processes start and are killed and restarted
@TRANSPORTS
def test_two_capture_nodes_share_one_trigger_schedule_and_route_requests_to_their_cameras(
    transport: str,
) -> None:
    """4 mock cameras over 2 node processes: complete sets of one trigger index, previews and settings per camera,
    and a killed node restarts while the other keeps delivering."""
    from appliance.nodes import split_cameras

    assert split_cameras(4, 2) == [(0, 2), (2, 4)] and split_cameras(1, 2) == [(0, 1)]
    specs = [CameraSpec(f"mock://paper/{i}", {"fps": 30.0, "scene": "walk"}, {}) for i in range(4)]
    pc = _node_capture(transport)(
        specs,
        30.0,
        [0, 1, 2, 3],
        {},
        NodeProcessOptions(deadline_ms=100.0, queue_size=64, restart_backoff_s=0.2, nodes=2),
    )
    pc.start()
    try:
        assert pc.wait_first_attempts(60)
        # the second node may start its cameras a little later: wait for a complete set before counting
        wait_until(lambda: _sets_complete(pc), 30.0, "complete frame sets from both nodes", poll_s=0.0)
        _drain(pc)
        sets = [s for s in (pc.assembler.get(5.0) for _ in range(10)) if s is not None]
        done = [s for s in sets if s.complete]
        assert len(done) >= 9, f"only {len(done)} of {len(sets)} sets complete: the nodes' triggers disagree"
        last = done[-1]
        assert [cf.camera_index for cf in last.frames if cf is not None] == [0, 1, 2, 3]
        assert len({cf.frame.trigger_seq for cf in last.frames if cf is not None}) == 1
        assert all(cf is not None and cf.blobs is not None and len(cf.blobs) > 0 for cf in last.frames)
        jpeg = pc.jpeg(3, 70)
        assert jpeg is not None and jpeg[:2] == b"\xff\xd8"
        assert pc.apply_settings(2, {"exposure_us": 600.0})["exposure_us"] == 600.0
        assert pc.settings(2)["exposure_us"] == 600.0 and pc.settings(1).get("exposure_us") != 600.0

        proc = pc.node_processes[1]
        assert proc is not None
        proc.kill()
        wait_until(
            lambda: pc.node_restarts == 1 and pc.metrics(3).connected, 60.0, "the node restarted", poll_s=0.1
        )
        assert pc.node_restarts == 1 and pc.metrics(0).connected
        wait_until(lambda: _sets_complete(pc), 30.0, "complete frame sets after the restart", poll_s=0.0)
        _drain(pc)
        after = [s for s in (pc.assembler.get(5.0) for _ in range(5)) if s is not None]
        assert sum(s.complete for s in after) >= 4  # the restarted node rejoins the same schedule
    finally:
        pc.stop()
    assert not pc.running and not any(pc.metrics(i).connected for i in range(4))


@pytest.mark.slow  # node processes start
def test_on_the_zenoh_transport_the_appliance_fuses_previews_and_each_camera_keeps_its_own_threshold(
    tmp_path: Any,
) -> None:
    """`capture.transport = "zenoh"`: the single host's nodes are the cluster's node code, reached over Zenoh;
    through the REST API and the live stream the appliance works as on pipes: fused frames, a preview, and a
    threshold set on one camera reaching that camera's detection inside its node (and no other camera's)."""
    from fastapi.testclient import TestClient

    from appliance.compose import build_appliance
    from tests.test_api import make_config
    from web.app import create_app

    config = make_config(tmp_path, capture={"workers": "process", "transport": "zenoh", "nodes": 2})
    with TestClient(create_app(build_appliance(config)), base_url="http://127.0.0.1") as c:

        def blobs() -> list[int]:
            ids = [cam["id"] for cam in c.get("/api/v1/rig").json()["rig"]["cameras"]][:2]
            with c.websocket_connect("ws://127.0.0.1/api/v1/live?blobs=true") as ws:
                last = [ws.receive_json() for _ in range(6)][-1]
            by_id = {b["camera"]: len(b["xy_px"]) for b in last["blobs"]}
            return [by_id.get(i, 0) for i in ids]

        wait_until(lambda: min(blobs()) > 0, 60.0, "blobs from both nodes' cameras")
        assert c.get("/api/v1/status").json()["pipeline"]["fused"] > 0
        r = c.get("/api/v1/cameras/1/image")
        assert r.status_code == 200 and r.content[:2] == b"\xff\xd8", r.text
        r = c.patch("/api/v1/cameras/1", json={"threshold": 250})  # above the mock markers' peak (235)
        assert r.status_code == 200 and r.json()["settings"]["threshold"] == 250, r.text
        wait_until(lambda: (b := blobs())[1] == 0 and b[0] > 0, 30.0, "camera 1 alone blind")
