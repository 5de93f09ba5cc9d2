"""The mock camera: what it renders (blob sizes, noise, ghosts, exposure) and how it behaves as a device."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from drivers.base import CameraDevice
from drivers.config import MockCameraConfig
from drivers.mock import MockCamera, MockRenderer
from drivers.registry import open_camera
from mvcap.detection import detect_blobs
from mvcap.errors import ConfigError, DriverError
from mvcap.presets import make_preset
from mvcap.rigfile import save_rig
from mvcap.world import Scene, get_scene


@pytest.fixture(scope="module")
def walk() -> Scene:
    return get_scene("walk")


def test_same_seed_gives_byte_identical_frames_and_another_seed_other_noise(walk: Scene) -> None:
    rig = make_preset("paper")
    a = MockRenderer(rig, walk, seed=3, ghosts_per_frame=2)
    b = MockRenderer(rig, walk, seed=3, ghosts_per_frame=2)
    c = MockRenderer(rig, walk, seed=4, ghosts_per_frame=2)
    for cam, k in ((0, 10), (5, 321)):
        assert a.render(cam, k).tobytes() == b.render(cam, k).tobytes()
        other = c.render(cam, k)
        assert other.shape == (480, 752) and other.dtype == np.uint8
        assert np.count_nonzero(other != a.render(cam, k)) > 0.5 * other.size
    # consecutive frames get different noise too (not one frozen noise image)
    assert np.count_nonzero(a.render(0, 11) != a.render(0, 10)) > 0.5 * 480 * 752


def test_background_and_noise_levels(walk: Scene) -> None:
    img = MockRenderer(make_preset("paper"), walk, noise_sigma=2.0, background=12.0).render(2, 50)
    dark = img[img < 60]
    assert dark.mean() == pytest.approx(12.0, abs=0.3) and dark.std() == pytest.approx(2.0, abs=0.3)


def test_blob_size_follows_distance() -> None:
    """diameter_px = f · d / depth: a marker twice as far is half as wide."""
    rig = make_preset("paper")
    cam = rig.cameras[0]
    centre, axis = cam.center_mm, cam.optical_axis
    pos = np.stack([centre + 1500 * axis + [60, 0, 0], centre + 3000 * axis - [60, 0, 0]])[None]
    scene = Scene("two", 30.0, pos, ("near", "far"), marker_diameter_mm=25.0)
    r = MockRenderer(rig, scene)
    d = r.diameter_px(0, 0)
    assert d == pytest.approx(500 * 25 / cam.depth_mm(pos[0]), rel=1e-9)
    assert d[0] == pytest.approx(2 * d[1], rel=0.1)
    blobs = detect_blobs(r.render(0, 0), 0, 0, 0)
    assert len(blobs) == 2
    truth = r.truth_px(0, 0)
    near = np.argmin(np.linalg.norm(blobs.xy_px - truth[0], axis=1))
    far = 1 - near
    assert blobs.radius_px[near] > 1.6 * blobs.radius_px[far]
    assert blobs.radius_px[near] == pytest.approx(d[0] / 2, abs=1.0)


def test_exposure_scales_brightness(walk: Scene) -> None:
    rig = make_preset("paper")
    bright = detect_blobs(MockRenderer(rig, walk, exposure_us=1000).render(3, 40), 3, 40, 0)
    dim = detect_blobs(MockRenderer(rig, walk, exposure_us=500).render(3, 40), 3, 40, 0)
    assert len(bright) > 5 and len(bright) - 2 <= len(dim) <= len(bright)  # faint small blobs may drop out
    assert np.median(dim.peak) < 0.6 * np.median(bright.peak)


def test_ghosts_add_stray_blobs(walk: Scene) -> None:
    r = MockRenderer(make_preset("paper"), walk, ghosts_per_frame=5, seed=1)
    ghosts = r.ghosts(1, 200)
    assert len(ghosts.xy_px) > 0
    img = r.render(1, 200)
    for x, y in ghosts.xy_px.round().astype(int).tolist():
        assert img[y, x] > 60 or img[y - 1 : y + 2, x - 1 : x + 2].max() > 30


def _open(url: str = "mock://paper/0", **options: object) -> MockCamera:
    cam = open_camera(url, {"scene": "walk", "realtime": False, **options})
    assert isinstance(cam, MockCamera)
    return cam


def test_open_camera_gives_a_device_with_sequences_and_monotonic_time() -> None:
    cam = _open(fps=120.0)
    assert isinstance(cam, CameraDevice)
    assert cam.info.image_size == (752, 480) and cam.info.serial == "mock-paper-a"
    frames = [cam.grab() for _ in range(5)]
    assert [f.driver_seq for f in frames] == [0, 1, 2, 3, 4]
    assert [f.trigger_seq for f in frames] == [0, 1, 2, 3, 4]
    t_host = [f.t_host_ns for f in frames]
    assert t_host == sorted(t_host) and len(set(t_host)) == 5
    periods = np.diff([f.t_sensor_ns for f in frames])
    assert np.all(np.abs(periods - 1e9 / 120) <= 1)
    assert frames[0].image.shape == (480, 752) and not frames[0].image.flags.writeable
    assert frames[0].camera_id == 0
    cam.close()
    cam.close()  # idempotent
    with pytest.raises(DriverError, match="closed"):
        cam.grab()


def test_at_240_fps_the_walk_moves_every_frame_as_a_240_hz_camera_sees_it() -> None:
    """The walk is a 120 Hz scene. A camera at 240 fps used to show each of its frames twice: a stop-and-go
    no marker does, which cost the tracker ~40 % more per frame set. The procedural walk is now sampled at the
    camera's rate: frame 2k is the 120 Hz camera's frame k, and frame 2k+1 lies between k and k+1."""

    def centroids(cam: MockCamera, n: int) -> list[np.ndarray]:
        out = []
        for i in range(n):
            f = cam.grab()
            out.append(detect_blobs(f.image, 0, i, f.t_sensor_ns).xy_px)
        cam.close()
        return out

    fast, slow = centroids(_open(fps=240.0), 6), centroids(_open(fps=120.0), 3)
    for a, b in itertools.pairwise(fast):  # every frame moves
        assert len(a) != len(b) or not np.allclose(a, b, atol=0.05)

    def near(p: np.ndarray, q: np.ndarray) -> np.ndarray:
        return np.asarray(np.linalg.norm(p[:, None] - q[None], axis=2).min(axis=1))

    for k in range(3):
        assert np.median(near(fast[2 * k], slow[k])) < 0.05  # the same instant, up to the sensor noise
    for k in range(2):
        mid = near(fast[2 * k + 1], slow[k])  # half a 120 Hz step on: nearer to neither frame than halfway
        assert np.median(mid) > 0.05 and np.median(near(fast[2 * k + 1], slow[k + 1])) > 0.05


def test_cameras_share_one_schedule_per_fps() -> None:
    a, e = _open("mock://paper/a", fps=50.0), _open("mock://paper/e", fps=50.0)
    fa, fe = [a.grab() for _ in range(3)], [e.grab() for _ in range(3)]
    assert [f.trigger_seq for f in fa] == [f.trigger_seq for f in fe]
    assert [f.t_sensor_ns for f in fa] == [f.t_sensor_ns for f in fe]
    assert fe[0].camera_id == 4


def test_realtime_frames_arrive_after_their_exposure() -> None:
    cam = open_camera("mock://ring/c", {"scene": "walk", "fps": 200.0, "realtime": True})
    frames = [cam.grab(timeout_s=1.0) for _ in range(4)]
    assert all(f.t_host_ns >= f.t_sensor_ns for f in frames)
    seqs = [f.trigger_seq for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == 4


def test_dropped_frames_skip_trigger_sequence_not_driver_sequence() -> None:
    cam = _open(drop_prob=0.3, seed=2)
    frames = [cam.grab() for _ in range(30)]
    trig = np.array([f.trigger_seq for f in frames])
    assert [f.driver_seq for f in frames] == list(range(30))
    assert np.all(np.diff(trig) >= 1) and np.any(np.diff(trig) > 1)
    assert cam.frames_dropped == trig[-1] + 1 - 30


def test_rig_json_url_and_settings(tmp_path: Path) -> None:
    path = tmp_path / "rig.json"
    save_rig(make_preset("ring"), path)
    cam = open_camera(f"mock://{path}/2", {"scene": "walk", "realtime": False})
    assert cam.info.image_size == (752, 480)
    before = cam.grab()
    now = cam.apply_settings({"exposure_us": 400.0, "gain_db": 0.0})
    assert now["exposure_us"] == 400.0
    after = cam.grab()
    assert after.exposure_us == 400.0 and after.image.max() < before.image.max()
    with pytest.raises(ConfigError, match="unknown camera setting"):
        cam.apply_settings({"shutter": 1})
    with pytest.raises(ConfigError, match="exposure_us"):
        cam.apply_settings({"exposure_us": -5})


@pytest.mark.parametrize(
    ("url", "problem"),
    [
        ("mock://paper/9", "no camera '9'"),
        ("mock://paper/z", "no camera 'z'"),
        ("mock://paper", "expected mock://"),
        ("mock://studio/0", "not a preset"),
        ("mock:///no/such/rig.json/0", "no such rig file"),
    ],
)
def test_bad_url_is_a_config_error_naming_the_url(url: str, problem: str) -> None:
    with pytest.raises(ConfigError, match=problem) as info:
        open_camera(url, {"scene": "walk"})
    assert url in str(info.value)


def test_options_are_validated() -> None:
    with pytest.raises(ConfigError, match="fps"):
        open_camera("mock://paper/0", {"fps": 0})
    with pytest.raises(ConfigError, match="colour"):
        open_camera("mock://paper/0", {"colour": True})
    with pytest.raises(ConfigError, match="unknown scene"):
        open_camera("mock://paper/0", {"scene": "dance"})
    schema = MockCameraConfig.model_json_schema()
    assert all("description" in p for p in schema["properties"].values())


def test_cameras_opened_at_once_on_threads_give_the_frames_they_give_opened_one_by_one() -> None:
    """A capture node opens its cameras on a thread each; they share the scene, noise bank and blob stamps."""
    from concurrent.futures import ThreadPoolExecutor

    urls = [f"mock://paper/{i}" for i in range(4)]
    with ThreadPoolExecutor(len(urls)) as pool:
        together = list(pool.map(lambda url: _open(url, seed=7), urls))
    alone = [_open(url, seed=7) for url in urls]
    for a, b in zip(together, alone, strict=True):
        for _ in range(3):
            fa, fb = a.grab(), b.grab()
            assert fa.camera_id == fb.camera_id and np.array_equal(fa.image, fb.image)
