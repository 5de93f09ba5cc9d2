"""The replay camera (`replay://`): frames held in memory, served at the trigger rate like a real camera's buffers.

Against the real mock renderer (the frames it would have rendered), real PNG files written by `mvcap render`'s
writer, and a real `mvcap run` subprocess fusing eight replay cameras.
"""

from __future__ import annotations

import itertools
import time
import tomllib
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from appliance.config import parse_config
from appliance.imagefiles import render_to_folders
from bench.harness import MvcapRun
from drivers.base import CaptureContext
from drivers.mock import MockRenderer
from drivers.registry import camera_sync_source, open_camera
from drivers.replay import ReplayCamera, held_index
from mvcap.errors import ConfigError, DeviceNotFoundError
from mvcap.world import get_scene, resolve_rig
from tests.waiting import wait_until


def _renderer(seed: int = 0, rate_hz: float | None = None) -> tuple[MockRenderer, float]:
    scene = get_scene("walk", seed, rate_hz)  # at the camera's rate, as the replay samples the walk
    return MockRenderer(resolve_rig("paper", scene), scene, seed=seed), scene.rate_hz


def _open(url: str, fps: float = 240.0, **options: object) -> ReplayCamera:
    cam = open_camera(url, options, CaptureContext(camera_index=0, fps_hz=fps, scene="walk", seed=0))
    assert isinstance(cam, ReplayCamera)
    return cam


def test_frames_served_are_the_frames_the_mock_renders_and_loop_back_and_forth() -> None:
    cam = _open("replay://mock/paper/2", fps=240.0, frames=5, realtime=False)
    renderer, scene_rate = _renderer(rate_hz=240.0)
    frames = [cam.grab() for _ in range(13)]
    held = [renderer.render(2, round(k * scene_rate / 240.0)) for k in range(5)]
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(f.image, held[held_index(k, 5, "pingpong")])
    assert [held_index(k, 5, "pingpong") for k in range(10)] == [0, 1, 2, 3, 4, 3, 2, 1, 0, 1]
    assert frames[0].camera_id == renderer.rig.cameras[2].id
    assert not frames[0].image.flags.writeable  # the held buffer itself, read-only
    assert frames[5].image is frames[3].image  # served from memory, never copied or rendered again
    cam.close()


def test_wrap_loop_starts_again_at_the_first_frame() -> None:
    cam = _open("replay://mock/paper/0", frames=3, realtime=False, loop="wrap")
    images = [cam.grab().image for _ in range(7)]
    assert images[3] is images[0] and images[6] is images[0] and images[4] is images[1]


def test_paced_by_the_trigger_rate_with_monotonic_sequence_and_times() -> None:
    fps = 50.0
    cam = _open("replay://mock/paper/1", fps=fps, frames=4)
    frames = [cam.grab() for _ in range(12)]
    period_ns = round(1e9 / fps)
    seqs = [f.trigger_seq for f in frames]
    # One frame per trigger; a consumer that fell behind (a loaded machine) skips ahead, and every trigger it
    # skipped is counted, never lost silently.
    assert all(b > a for a, b in itertools.pairwise(seqs))
    assert seqs[-1] - seqs[0] + 1 - len(seqs) == cam.frames_dropped
    assert [f.driver_seq for f in frames] == list(range(12))
    assert all(
        b.t_sensor_ns - a.t_sensor_ns == period_ns * (b.trigger_seq - a.trigger_seq)
        for a, b in itertools.pairwise(frames)
    )
    assert all(b.t_host_ns > a.t_host_ns for a, b in itertools.pairwise(frames))
    assert all(f.t_host_ns >= f.t_sensor_ns for f in frames)  # handed over at its trigger, never before


def test_cameras_of_one_rate_share_one_trigger_schedule_and_take_the_capture_epoch() -> None:
    a = _open("replay://mock/paper/0", fps=150.0, frames=2)
    b = _open("replay://mock/paper/1", fps=150.0, frames=2)
    fa, fb = a.grab(), b.grab()
    assert (fb.t_sensor_ns - fa.t_sensor_ns) == (fb.trigger_seq - fa.trigger_seq) * round(1e9 / 150.0)
    epoch = time.monotonic_ns() - 1_000_000_000
    ctx = CaptureContext(fps_hz=100.0, trigger_epoch_ns=epoch)
    c = open_camera("replay://mock/paper/0", {"frames": 2}, ctx)
    f = c.grab()
    assert f.t_sensor_ns == epoch + f.trigger_seq * 10_000_000 and f.trigger_seq >= 100


def test_a_consumer_behind_the_buffer_ring_loses_the_oldest_frames_counted() -> None:
    cam = _open("replay://mock/paper/0", fps=1000.0, frames=2)
    first = cam.grab()
    time.sleep(0.05)  # the consumer stalls for ~50 triggers (what is asserted is the count, not the time)
    after = cam.grab()
    assert after.trigger_seq - first.trigger_seq - 1 == cam.frames_dropped > 0


def test_a_folder_of_rendered_images_is_replayed(tmp_path: Path) -> None:
    renderer, _ = _renderer()
    render_to_folders(renderer, renderer.rig, [3], [10, 11, 12], tmp_path)
    folder = tmp_path / renderer.rig.cameras[3].name
    cam = open_camera(f"replay://{folder}", {"camera_id": 7, "realtime": False}, CaptureContext(fps_hz=120.0))
    frames = [cam.grab() for _ in range(4)]
    for k, f in zip((10, 11, 12, 11), frames, strict=True):
        np.testing.assert_array_equal(f.image, cv2.imread(str(folder / f"{k:06d}.png"), cv2.IMREAD_GRAYSCALE))
    assert frames[0].camera_id == 7
    assert cam.info.image_size == renderer.rig.cameras[3].image_size


def test_bad_urls_and_settings_say_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(DeviceNotFoundError, match="not a folder"):
        open_camera(f"replay://{tmp_path / 'nothing'}")
    with pytest.raises(DeviceNotFoundError, match="no images"):
        open_camera(f"replay://{tmp_path}")
    with pytest.raises(ConfigError, match="no camera 'zz'"):
        open_camera("replay://mock/paper/zz", {"frames": 2})
    with pytest.raises(ConfigError, match="options"):
        open_camera("replay://mock/paper/0?frames=3")
    with pytest.raises(ConfigError, match="frames"):
        open_camera("replay://mock/paper/0", {"frames": 1})
    cam = _open("replay://mock/paper/0", frames=2)
    with pytest.raises(ConfigError, match="takes no settings"):
        cam.apply_settings({"exposure_us": 500})
    assert list(cam.setting_ranges) == ["fps_hz"]  # neither exposure nor gain; the rate is the trigger's
    assert (cam.setting_ranges["fps_hz"].read_only or "").startswith("set by the trigger")
    assert camera_sync_source("replay://mock/paper/0") == "software-schedule"


def test_a_config_file_checks_replay_options() -> None:
    base = 'schema_version = 1\nrig = "paper"\n[[cameras]]\nurl = "replay://mock/paper/0"\n'
    cfg = parse_config(tomllib.loads(base + "[cameras.options]\nframes = 24\n"))
    assert cfg.cameras[0].backend_options() == {"frames": 24}
    with pytest.raises(ConfigError, match="exposure"):
        parse_config(tomllib.loads(base + "[cameras.options]\nexposure_us = 500\n"))


@pytest.mark.slow
@pytest.mark.e2e
def test_mvcap_run_with_replay_cameras_fuses(tmp_path: Path) -> None:
    cams = "".join(
        f'[[cameras]]\nurl = "replay://mock/paper/{i}"\n[cameras.options]\nframes = 24\n' for i in range(8)
    )
    config = tmp_path / "replay.toml"
    config.write_text(
        'schema_version = 1\nrig = "paper"\nscene = "walk"\n[capture]\nfps_hz = 120.0\n'
        f'[recording]\nfolder = "{tmp_path / "takes"}"\nmin_free_mb = 0.0\n[server]\nhost = "127.0.0.1"\n{cams}'
    )
    with MvcapRun(config, tmp_path / "run.log", port=0, startup_timeout_s=90) as server:
        status = wait_until(
            lambda: (s := server.status())["pipeline"]["fused"] >= 50 and s,
            60,
            "50 fused frame sets from replay cameras",
            poll_s=0.2,
        )
        assert all(c["connected"] and c["model"] == "mvcap replay camera" for c in status["cameras"])
        assert status["capture"]["complete_sets"] > 0
        markers = httpx.get(f"{server.url}/api/v1/markers/latest", timeout=5).json()
        assert len(markers["markers"]) > 0, markers  # the walk scene's markers, tracked
