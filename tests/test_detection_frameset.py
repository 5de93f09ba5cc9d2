"""FrameSetDetector: a set of frames detected across threads gives exactly detect_blobs' answer per frame."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from drivers.mock import MockRenderer
from mvcap.detection import DetectionConfig, FrameSetDetector, detect_blobs
from mvcap.errors import ConfigError
from mvcap.messages import Blobs2D
from mvcap.presets import make_preset
from mvcap.world import get_scene

_FIELDS = ("camera_id", "frame_index", "t_ns", "xy_px", "area_px", "radius_px", "roundness", "peak", "merged")


@pytest.fixture(scope="module")
def frame_sets() -> list[list[np.ndarray]]:
    """Three sets of the paper rig's 8 mock cameras during the walk."""
    renderer = MockRenderer(make_preset("paper"), get_scene("walk"), seed=0)
    return [[renderer.render(c, k) for c in range(8)] for k in (0, 700, 1500)]


def _same(a: Blobs2D, b: Blobs2D) -> bool:
    return all(np.array_equal(getattr(a, name), getattr(b, name)) for name in _FIELDS)


def _pool_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("mvcap-detect")]


@pytest.mark.parametrize("n_threads", [1, 2, 3])
def test_each_frame_gets_detect_blobs_answer_in_order(
    frame_sets: list[list[np.ndarray]], n_threads: int
) -> None:
    ids = [10, 11, 12, 13, 14, 15, 16, 17]
    config = DetectionConfig(threshold=50)
    with FrameSetDetector(n_threads, config) as detector:
        for k, images in enumerate(frame_sets):
            times = [1000 * k + c for c in range(8)]
            got = detector.detect(images, ids, k, times)
            want = [
                detect_blobs(img, cid, k, t, config) for img, cid, t in zip(images, ids, times, strict=True)
            ]
            assert len(got) == 8
            assert all(_same(g, w) for g, w in zip(got, want, strict=True))
            assert sum(len(b) for b in got) > 50  # the actor's markers, not empty frames


def test_one_frame_index_and_time_serve_the_whole_set(frame_sets: list[list[np.ndarray]]) -> None:
    with FrameSetDetector(2) as detector:
        got = detector.detect(frame_sets[0], range(8), 42, 7_000)
    assert [(b.camera_id, b.frame_index, b.t_ns) for b in got] == [(c, 42, 7_000) for c in range(8)]


def test_close_stops_the_threads_and_the_detector(frame_sets: list[list[np.ndarray]]) -> None:
    before = len(_pool_threads())
    detector = FrameSetDetector(2)
    detector.detect(frame_sets[0], range(8), 0, 0)
    assert len(_pool_threads()) > before
    detector.close()
    detector.close()  # idempotent
    assert len(_pool_threads()) == before
    with pytest.raises(ConfigError, match="closed"):
        detector.detect(frame_sets[0], range(8), 0, 0)


@pytest.mark.parametrize("n_threads", [1, 2])
@pytest.mark.parametrize(
    "bad", [np.zeros((480, 752), np.float32), np.zeros((480, 752, 3), np.uint8)], ids=["float", "colour"]
)
def test_a_bad_image_raises_detect_blobs_error_naming_its_camera(
    frame_sets: list[list[np.ndarray]], n_threads: int, bad: np.ndarray
) -> None:
    images = list(frame_sets[0])
    images[5] = bad
    with pytest.raises(ConfigError) as alone:
        detect_blobs(bad, 15, 0, 0)
    assert "camera 15" in str(alone.value)
    with FrameSetDetector(n_threads) as detector, pytest.raises(ConfigError) as in_set:
        detector.detect(images, range(10, 18), 0, 0)
    assert str(in_set.value) == str(alone.value)


def test_mismatched_lengths_and_thread_count_are_refused(frame_sets: list[list[np.ndarray]]) -> None:
    with pytest.raises(ConfigError, match="n_threads"):
        FrameSetDetector(0)
    with FrameSetDetector(1) as detector:
        with pytest.raises(ConfigError, match="camera ids"):
            detector.detect(frame_sets[0], range(7), 0, 0)
        with pytest.raises(ConfigError, match="times"):
            detector.detect(frame_sets[0], range(8), 0, [0, 1])
        assert detector.detect([], [], 0, 0) == []
