"""Bounded latency under overload: a fusion stage slower than the frame rate makes the appliance drop frame sets,
counted, instead of queueing them, and the status names fusion as the bottleneck.

Real replay cameras in capture threads, the real tracker slowed by a fixed delay per frame set (the overload),
the real status service and its web model. Counts and states are asserted, never timings.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from appliance.capture import CapturedFrame, FrameSetAssembler
from appliance.compose import Appliance, build_appliance, default_tracker
from appliance.config import AppConfig, parse_config
from appliance.pipeline import Fuser, Pipeline
from appliance.status import find_bottleneck
from appliance.tracking_setup import build_setup
from mvcap.messages import Blobs2D, Frame, FusedFrame, LocalTracks
from tests.waiting import wait_until
from web.models import StatusOut

FPS_HZ = 120.0


class SlowFuser:
    """The real tracker, taking `delay_s` more per frame set: fusion slower than the cameras (3 frame periods)."""

    def __init__(self, inner: Fuser, delay_s: float) -> None:
        self._inner = inner
        self._delay_s = delay_s
        self.indices: list[int] = []

    def step(self, blobs: Sequence[Blobs2D], frame_index: int, t_ns: int) -> FusedFrame:
        time.sleep(self._delay_s)  # the overload under test, not a wait
        self.indices.append(frame_index)
        return self._inner.step(blobs, frame_index, t_ns)

    @property
    def last_local_tracks(self) -> list[LocalTracks]:
        return self._inner.last_local_tracks

    def reset(self) -> None:
        self._inner.reset()


def _config(tmp_path: Path, **capture: Any) -> AppConfig:
    return parse_config(
        {
            "schema_version": 1,
            "rig": "paper",
            "scene": "walk",
            "cameras": [{"url": f"replay://mock/paper/{i}", "options": {"frames": 8}} for i in range(4)],
            "capture": {"fps_hz": FPS_HZ, "workers": "threads", **capture},
            "recording": {"folder": str(tmp_path / "takes"), "min_free_mb": 1.0},
        },
        "test",
    )


@pytest.fixture
def overloaded(tmp_path: Path) -> Iterator[tuple[Appliance, SlowFuser]]:
    config = _config(tmp_path)
    fuser = SlowFuser(default_tracker(config, build_setup(config)), delay_s=3 / FPS_HZ)
    appliance = build_appliance(config, tracker=fuser)
    appliance.start()
    try:
        yield appliance, fuser
    finally:
        appliance.close()


@pytest.mark.slow
def test_a_slow_fusion_drops_sets_counted_and_is_named_the_bottleneck(
    overloaded: tuple[Appliance, SlowFuser],
) -> None:
    appliance, fuser = overloaded
    queue_size = appliance.config.capture.queue_size

    def saturated_window() -> Any:
        s = appliance.status.status()
        return s if s.bottleneck.saturated and s.pipeline.fused >= 30 else None

    status = wait_until(saturated_window, 30, "a status window with fusion saturated")
    assert status.bottleneck.stage == "fusion", status.bottleneck
    assert "bottleneck: fusion" in status.state
    stages = {st.name: st for st in status.bottleneck.stages}
    assert list(stages) == ["capture", "detection", "fusion", "publish"]
    assert stages["fusion"].dropped > 0
    busy = {k: v.busy_percent for k, v in stages.items() if v.busy_percent is not None}
    assert max(busy, key=lambda k: busy[k]) == "fusion"
    # dropped, not queued: sets are counted as dropped, and the set being fused is never more than the queue's
    # length behind the newest one assembled
    assert status.capture.dropped_sets > 0
    assert (
        status.capture.dropped_sets + status.pipeline.stale_sets + status.pipeline.fused
        <= status.capture.sets
    )
    assert 0 < status.pipeline.max_sets_behind <= queue_size + 1
    skips = [b - a for a, b in itertools.pairwise(fuser.indices)]
    assert max(skips) > 1  # sets were skipped to keep up...
    assert min(skips) >= 1  # ...and time only went forward
    assert status.cpu.cores >= 1 and status.cpu.total_percent >= 0
    StatusOut.model_validate(status)  # every field reaches the API


@pytest.mark.parametrize(
    ("busy", "dropped", "queue_dropped", "stage", "saturated"),
    [
        ({"detection": 0.0, "fusion": 0.2, "publish": 0.9}, {}, 3, "publish", True),
        ({"detection": 0.9, "fusion": 0.2, "publish": 0.1}, {}, 3, "detection", True),
        (
            {"detection": None, "fusion": 0.4, "publish": 0.1},
            {"detection": 5, "capture": 2},
            0,
            "detection",
            True,
        ),
        ({"detection": None, "fusion": 0.4, "publish": 0.1}, {"capture": 2}, 0, "capture", True),
        ({"capture": None, "detection": 0.6, "fusion": 0.4, "publish": 0.1}, {}, 0, "detection", False),
        ({"capture": None, "detection": None, "fusion": 0.0, "publish": 0.0}, {}, 0, None, False),
    ],
)
def test_the_bottleneck_is_named_from_drops_first_then_busy_time(
    busy: dict[str, float | None],
    dropped: dict[str, int],
    queue_dropped: int,
    stage: str | None,
    saturated: bool,
) -> None:
    got_stage, got_saturated, reason = find_bottleneck(busy, dropped, queue_dropped)
    assert (got_stage, got_saturated) == (stage, saturated), reason
    assert reason


def test_sets_dropped_from_the_fusion_queue_never_blame_detection_in_the_capture_nodes() -> None:
    busy = {"capture": None, "detection": 0.9, "fusion": 0.3, "publish": 0.05}  # detection: the nodes' share
    stage, saturated, _ = find_bottleneck(busy, {}, 4, fusion_thread=("fusion", "publish"))
    assert (stage, saturated) == ("fusion", True)


@pytest.mark.slow
def test_with_capture_nodes_the_status_times_their_detection_and_counts_their_cpu(tmp_path: Path) -> None:
    config = _config(tmp_path, workers="process", nodes=1)
    appliance = build_appliance(config)
    appliance.start()
    try:

        def measured() -> Any:
            s = appliance.status.status()
            stages = {st.name: st for st in s.bottleneck.stages}
            ok = s.pipeline.fused > 0 and stages and (stages["detection"].busy_percent or 0) > 0
            return s if ok and s.cpu.nodes_percent > 0 else None

        status = wait_until(measured, 60, "a status window with the capture node's detection timed")
    finally:
        appliance.close()
    stages = {st.name: st for st in status.bottleneck.stages}
    assert stages["capture"].busy_percent is None  # grabbing in the node is not timed apart
    assert stages["fusion"].busy_percent is not None
    assert status.cpu.total_percent >= status.cpu.nodes_percent > 0
    assert status.bottleneck.stage in ("detection", "fusion", "publish")


def _captured(seq: int, t_ns: int) -> CapturedFrame:
    image = np.zeros((4, 4), dtype=np.uint8)
    empty = np.zeros(0)
    blobs = Blobs2D(0, seq, t_ns, np.zeros((0, 2)), empty, empty, empty, empty, np.zeros(0, dtype=bool))
    return CapturedFrame(0, Frame(0, seq, seq, t_ns, t_ns, image), blobs, t_ns)


def test_a_set_older_than_the_age_limit_when_its_turn_comes_is_dropped_unfused_and_counted(
    tmp_path: Path,
) -> None:
    config = _config(tmp_path)
    fuser = SlowFuser(default_tracker(config, build_setup(config)), delay_s=0.0)
    assembler = FrameSetAssembler(1, round(1e9 / FPS_HZ), 10**9)
    pipeline = Pipeline(assembler, fuser, lambda live: None, max_set_age_ns=50_000_000)
    now = time.monotonic_ns()
    assembler.add(_captured(0, now - 1_000_000_000))  # grabbed a second ago: too late to be worth fusing
    assembler.add(_captured(1, now))
    pipeline.start()
    try:
        wait_until(lambda: pipeline.metrics.fused >= 1, 10, "the fresh set fused")
    finally:
        pipeline.stop()
        pipeline.join(5)
    assert fuser.indices == [1]
    assert pipeline.metrics.stale == 1
