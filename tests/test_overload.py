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

import pytest

from appliance.compose import Appliance, build_appliance, default_tracker
from appliance.config import AppConfig, parse_config
from appliance.pipeline import Fuser
from appliance.status import find_bottleneck
from appliance.tracking_setup import build_setup
from mvcap.messages import Blobs2D, FusedFrame, LocalTracks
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
    assert status.capture.dropped_sets + status.pipeline.fused <= status.capture.sets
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
