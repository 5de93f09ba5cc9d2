"""The mock camera: a first-class camera backend that renders a scene through one camera of a rig.

Responsible for: turning marker trajectories (`mvcap.world`) into 8-bit mono frames as an IR mocap camera would
see them (each visible marker a bright blob of diameter f · d / depth placed to 1/16 px from pre-rendered
sub-pixel stamps, a background level, sensor noise from a precomputed noise bank, optional stray reflections
and dropped frames, brightness scaled by exposure and gain), the truth the frames were made from (pixel
positions, ghosts), and, as `MockCamera`, the `drivers.base.CameraDevice` contract: driver sequence, trigger
sequence and monotonic timestamps on one schedule shared by every mock camera of the same fps, paced in real
time (live appliance) or unpaced (offline runs, tests). Same seed → byte-identical frames.

NOT responsible for: which marker a camera can see (`mvcap.world.visibility` decides), detecting blobs
(`mvcap.detection`), threads, queues or frame-set assembly (`appliance`), motion blur (markers are rendered
as if the exposure were instantaneous; exposure only scales brightness).

URLs: `mock://<preset>/<camera index or name>` (`mock://paper/0`, `mock://ring/c`) or
`mock:///path/to/rig.json/<camera>`, resolved around the scene by `mvcap.world.resolve_rig`. Options are
`drivers.config.MockCameraConfig` fields; the frame rate, scene, seed and trigger epoch default to the
`CaptureContext`'s. Its sync source is "software-schedule" (`drivers.registry`).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from drivers.base import CameraInfo, CaptureContext, SettingRange, trigger_set_rate
from drivers.config import MockCameraConfig, camera_setting_ranges, with_capture_context, with_context
from drivers.schedule import TriggerSchedule
from mvcap import kernels
from mvcap.errors import ConfigError, DriverError, MvcapError
from mvcap.geometry import Camera, Rig
from mvcap.messages import Frame
from mvcap.presets import PRESETS, make_preset
from mvcap.world import Scene, get_scene, resolve_rig
from mvcap.world.visibility import VisibilityConfig, visibility

FloatArray = NDArray[np.float64]
ImageU8 = NDArray[np.uint8]
IntArray = NDArray[np.int64]

SUBPIXEL = 16  # stamps are pre-rendered on a 1/16 px grid
PSF_SIGMA_PX = 0.6  # lens blur of the blob edge
DIAMETER_STEP_PX = 0.25  # size buckets
MIN_DIAMETER_PX, MAX_DIAMETER_PX = 1.0, 80.0
REFERENCE_EXPOSURE_US = 1000.0  # `marker_peak` is the brightness at this exposure and 0 dB gain
NOISE_BANK_SIZE = 8
NOISE_PAD_PX = 32
TRUTH_BLOCK_FRAMES = 128  # truth (visibility + projection) is computed per block of scene frames
FILL_DELAY_S = 1.0  # a live camera computes the rest of its scene's truth after its first frames
MAX_LAG_FRAMES = 4  # a real camera's buffer: a consumer further behind loses the oldest frames
DEFAULT_FPS = 240.0  # without a capture's rate or an `fps` option
DEFAULT_SCENE = "walk"


# -- pixels --------------------------------------------------------------------------------------------------
@lru_cache(maxsize=512)
def _stamps(diameter_q: int, level: int) -> ImageU8:
    """Blob stamps (SUB, SUB, S, S) uint8 of diameter `diameter_q` × step, for every 1/SUB px offset.

    The profile is a disc blurred by the PSF (edge ½·erfc), integrated over each pixel by 4×4 supersampling.
    Pixel (i, j) covers [j − ½, j + ½] × [i − ½, i + ½], the convention of `Camera.project`.
    """
    from scipy.special import erfc

    radius = diameter_q * DIAMETER_STEP_PX / 2
    half = math.ceil(radius + 3 * PSF_SIGMA_PX + 1)
    grid = np.arange(-half, half + 1, dtype=np.float64)
    sup = (np.arange(4) + 0.5) / 4 - 0.5
    pts = (grid[:, None] + sup[None, :]).ravel()  # (S*4,), symmetric about 0
    offsets = (np.arange(SUBPIXEL) + 0.5) / SUBPIXEL - 0.5  # symmetric about 0
    size, n, m = grid.size, SUBPIXEL, SUBPIXEL // 2
    d2 = [(pts - o) ** 2 for o in offsets]
    # The samples of offset (n-1-iy, ix) are those of (iy, ix) upside down, of (ix, iy) their transpose, to
    # the bit (the same sums of the same squares): erfc is evaluated for one eighth of the offsets.
    base = {
        (iy, ix): 0.5
        * erfc((np.sqrt(d2[iy][:, None] + d2[ix][None, :]) - radius) / (math.sqrt(2) * PSF_SIGMA_PX))
        for iy in range(m)
        for ix in range(iy, m)
    }
    out = np.empty((n, n, size, size), dtype=np.uint8)
    row = np.empty((n, 4 * size, 4 * size))
    for iy in range(n):
        by = min(iy, n - 1 - iy)
        for ix in range(n):
            bx = min(ix, n - 1 - ix)
            v = base[by, bx] if by <= bx else base[bx, by].T
            row[ix] = v[:: -1 if by != iy else 1, :: -1 if bx != ix else 1]
        # each pixel's 4×4 samples summed in the order of `.mean(axis=(1, 3))` (x within a row, then the rows)
        sums = row.reshape(n, size, 4, size, 4).sum(axis=4)
        pix = (((sums[:, :, 0] + sums[:, :, 1]) + sums[:, :, 2]) + sums[:, :, 3]) / 16
        out[iy] = np.round(level * pix).astype(np.uint8)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=16)
def _noise_bank(seed: int, height: int, width: int, sigma: float, background: float) -> tuple[ImageU8, ...]:
    """Padded noise frames; a frame is a shifted window of one of them (fresh Gaussian noise costs 5 ms)."""
    rng = np.random.default_rng([seed, 0x4E015E])
    shape = (height + NOISE_PAD_PX, width + NOISE_PAD_PX)
    bank = []
    for _ in range(NOISE_BANK_SIZE):
        frame = np.clip(np.rint(rng.normal(background, sigma, shape)), 0, 255).astype(np.uint8)
        frame.setflags(write=False)
        bank.append(frame)
    return tuple(bank)


def _mix(*values: int) -> int:
    """splitmix64 of the values: a cheap deterministic hash for per-frame choices."""
    h = 0x9E3779B97F4A7C15
    for v in values:
        h = (h ^ (v & 0xFFFFFFFFFFFFFFFF)) * 0xBF58476D1CE4E5B9 & 0xFFFFFFFFFFFFFFFF
        h = (h ^ (h >> 27)) * 0x94D049BB133111EB & 0xFFFFFFFFFFFFFFFF
        h ^= h >> 31
    return h


@dataclass(frozen=True)
class Ghosts:
    """Stray reflections of one frame: `xy_px` (G, 2), `diameter_px` (G,), `elongated` (G,) streaks.

    Diameter 1 is a single-pixel sparkle (drawn into the nearest pixel); 3–6 px look like markers; 30 px is a
    lamp or a shiny surface; streaks are ghosts smeared 5 diameters long.
    """

    xy_px: FloatArray
    diameter_px: FloatArray
    elongated: NDArray[np.bool_]


@dataclass(frozen=True)
class _CameraTruth:
    uv_px: FloatArray  # (B, M, 2) NaN = not visible, for one block of B frames
    diameter_px: FloatArray  # (B, M)


class MockRenderer:
    """Renders frames of `scene` through the cameras of `rig`. Thread-safe for different cameras."""

    def __init__(
        self,
        rig: Rig,
        scene: Scene,
        seed: int = 0,
        noise_sigma: float = 2.0,
        ghosts_per_frame: float = 0.0,
        drop_prob: float = 0.0,
        static_reflections: int = 0,
        exposure_us: float = REFERENCE_EXPOSURE_US,
        background: float = 12.0,
        marker_peak: float = 235.0,
        gain_db: float = 0.0,
        visibility_config: VisibilityConfig | None = None,
    ) -> None:
        self.rig = rig
        self.scene = scene
        self.seed = int(seed)
        self.noise_sigma = float(noise_sigma)
        self.ghosts_per_frame = float(ghosts_per_frame)
        self.static_reflections = int(static_reflections)
        self.drop_prob = float(drop_prob)
        self.background = float(background)
        self.marker_peak = float(marker_peak)
        self.exposure_us = float(exposure_us)
        self.gain_db = float(gain_db)
        self._vis_config = visibility_config
        self._truth: dict[tuple[int, int], _CameraTruth] = {}
        self._lock = threading.Lock()

    @property
    def level(self) -> int:
        """Blob peak grey level after exposure and gain (saturates at 255)."""
        scale = self.exposure_us / REFERENCE_EXPOSURE_US * 10 ** (self.gain_db / 20)
        return int(min(255, max(1, round(self.marker_peak * scale))))

    def _truth_at(self, camera_index: int, scene_frame: int) -> tuple[FloatArray, FloatArray]:
        """(M, 2) pixels (NaN = unseen) and (M,) diameters, computed per block of frames on first use."""
        if not 0 <= camera_index < len(self.rig):
            raise ConfigError(
                f"rig {self.rig.name} has no camera index {camera_index} (0..{len(self.rig) - 1})"
            )
        if not 0 <= scene_frame < self.scene.n_frames:
            raise ConfigError(
                f"scene {self.scene.name} has frames 0..{self.scene.n_frames - 1}, not {scene_frame}"
            )
        block, row = divmod(scene_frame, TRUTH_BLOCK_FRAMES)
        truth = self._truth.get((camera_index, block))
        if truth is None:
            truth = self._compute_truth(camera_index, block)
            with self._lock:
                self._truth[(camera_index, block)] = truth
        return truth.uv_px[row], truth.diameter_px[row]

    def _compute_truth(self, camera_index: int, block: int) -> _CameraTruth:
        cam = self.rig.cameras[camera_index]
        lo = block * TRUTH_BLOCK_FRAMES
        frames = np.arange(lo, min(lo + TRUTH_BLOCK_FRAMES, self.scene.n_frames))
        _, uv = visibility(self.scene, self.rig, frames, [camera_index], self._vis_config)
        pts = np.nan_to_num(self.scene.positions_mm[frames].reshape(-1, 3))
        depth = cam.depth_mm(pts).reshape(frames.size, self.scene.n_markers)
        focal = float(cam.K[0, 0] + cam.K[1, 1]) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            diameter = focal * self.scene.marker_diameter_mm / depth
        return _CameraTruth(uv[:, 0], diameter)

    def prepare(self, camera_index: int) -> None:
        """Compute this camera's truth for the whole scene and warm the stamps, so that frames come fast."""
        for k in range(0, self.scene.n_frames, TRUTH_BLOCK_FRAMES):
            self._truth_at(camera_index, k)
        self.render(camera_index, 0)

    def prepare_live(self, camera_index: int) -> threading.Thread:
        """`prepare` for a live camera: the first block of truth and the stamps now, the rest of the scene on a
        daemon thread from `FILL_DELAY_S` on, so that the camera streams within a second (the whole scene's
        truth costs 0.2–0.4 s of CPU per camera, 2 s for 8, which at once would hold up the first frame sets).
        A frame whose block is not there yet computes it (~15 ms)."""
        self._truth_at(camera_index, 0)
        self.render(camera_index, 0)

        def fill() -> None:
            time.sleep(FILL_DELAY_S)
            for k in range(TRUTH_BLOCK_FRAMES, self.scene.n_frames, TRUTH_BLOCK_FRAMES):
                self._truth_at(camera_index, k)

        thread = threading.Thread(target=fill, name=f"mock-truth:{camera_index}", daemon=True)
        thread.start()
        return thread

    def truth_px(self, camera_index: int, scene_frame: int) -> FloatArray:
        """(M, 2) distorted pixel positions of the markers, NaN where this camera cannot see them."""
        return np.array(self._truth_at(camera_index, scene_frame)[0], dtype=np.float64)

    def diameter_px(self, camera_index: int, scene_frame: int) -> FloatArray:
        """(M,) apparent marker diameters, f · d / depth (NaN for missing markers)."""
        return np.array(self._truth_at(camera_index, scene_frame)[1], dtype=np.float64)

    def ghosts(self, camera_index: int, scene_frame: int) -> Ghosts:
        """The stray reflections drawn into this frame: some marker-like, some tiny, large or streaks."""
        if self.ghosts_per_frame <= 0:
            return Ghosts(np.zeros((0, 2)), np.zeros(0), np.zeros(0, dtype=bool))
        rng = np.random.default_rng([self.seed, 0x6405, camera_index, scene_frame])
        n = int(rng.poisson(self.ghosts_per_frame))
        w, h = self.rig.cameras[camera_index].image_size
        xy = rng.uniform([12.0, 12.0], [w - 13.0, h - 13.0], size=(n, 2))
        diameter = rng.choice([1.0, 3.0, 4.0, 5.0, 6.0, 30.0], size=n)
        elongated = rng.random(n) < 0.25
        return Ghosts(xy, diameter, elongated)

    def static_reflections_px(self, camera_index: int) -> FloatArray:
        """(S, 3) x, y, diameter of the camera's static reflections (a shiny screw, a lamp's glint): marker-like
        blobs at seeded places that stay put in every frame, the same for the same seed and camera."""
        if self.static_reflections <= 0:
            return np.zeros((0, 3))
        rng = np.random.default_rng([self.seed, 0x5747, camera_index])
        w, h = self.rig.cameras[camera_index].image_size
        xy = rng.uniform([40.0, 40.0], [w - 40.0, h - 40.0], size=(self.static_reflections, 2))
        return np.column_stack([xy, rng.uniform(4.0, 7.0, self.static_reflections)])

    def dropped(self, camera_index: int, trigger_seq: int) -> bool:
        """Whether this camera loses the frame of trigger `trigger_seq` (deterministic per seed)."""
        if self.drop_prob <= 0:
            return False
        return _mix(self.seed, 0xD409, camera_index, trigger_seq) / 2**64 < self.drop_prob

    def _noise(self, camera: Camera, camera_index: int, scene_frame: int) -> ImageU8:
        w, h = camera.image_size
        bank = _noise_bank(self.seed, h, w, self.noise_sigma, self.background)
        r = _mix(self.seed, camera_index, scene_frame)
        dy, dx = r % NOISE_PAD_PX, (r >> 8) % NOISE_PAD_PX
        return bank[(r >> 16) % NOISE_BANK_SIZE][dy : dy + h, dx : dx + w].copy()

    def render(self, camera_index: int, scene_frame: int) -> ImageU8:
        """The (H, W) uint8 image camera `camera_index` takes of scene frame `scene_frame`."""
        uv, diameter = self._truth_at(camera_index, scene_frame)
        k = scene_frame
        cam = self.rig.cameras[camera_index]
        img = self._noise(cam, camera_index, k)
        seen = np.isfinite(uv[:, 0])
        level = self.level
        static = self.static_reflections_px(camera_index)
        if kernels.active():  # every marker and reflection in one compiled call: the same pixels
            u = np.concatenate([uv[seen, 0], static[:, 0]])
            v = np.concatenate([uv[seen, 1], static[:, 1]])
            q, xi, yi, ix, iy = _stamp_indices(u, v, np.concatenate([diameter[seen], static[:, 2]]))
            kernels.draw_stamps(img, _STAMP_BANKS.get(q, level), q, xi, yi, ix, iy, SUBPIXEL)
        else:
            for (u, v), d in zip(uv[seen].tolist(), diameter[seen].tolist(), strict=True):
                _draw(img, u, v, d, level)
            for u, v, d in static.tolist():
                _draw(img, u, v, d, level)
        ghosts = self.ghosts(camera_index, k)
        for (u, v), d, streak in zip(
            ghosts.xy_px.tolist(), ghosts.diameter_px.tolist(), ghosts.elongated.tolist(), strict=True
        ):
            if streak:
                for s in np.linspace(-2.5, 2.5, 11) * d:
                    _draw(img, u + s, v + 0.4 * s, d, level)
            elif d <= MIN_DIAMETER_PX:
                img[round(v), round(u)] = level
            else:
                _draw(img, u, v, d, level)
        return img


def _stamp_indices(
    u: FloatArray, v: FloatArray, diameter_px: FloatArray
) -> tuple[IntArray, IntArray, IntArray, IntArray, IntArray]:
    """`_draw`'s arithmetic for many blobs at once: diameter bucket, centre pixel and sub-pixel offset (the same
    integers: `np.rint` rounds half to even as `round` does)."""
    q = np.rint(np.minimum(np.maximum(diameter_px, MIN_DIAMETER_PX), MAX_DIAMETER_PX) / DIAMETER_STEP_PX)
    xf, yf = np.floor(u + 0.5), np.floor(v + 0.5)
    ix = np.minimum(((u - xf + 0.5) * SUBPIXEL).astype(np.int64), SUBPIXEL - 1)
    iy = np.minimum(((v - yf + 0.5) * SUBPIXEL).astype(np.int64), SUBPIXEL - 1)
    return q.astype(np.int64), xf.astype(np.int64), yf.astype(np.int64), ix, iy


class _StampBanks:
    """Per brightness level, the `_stamps` of every diameter bucket used so far in one flat array, with each
    bucket's offset and stamp size: what `kernels.draw_stamps` reads. Grown (under a lock) when a frame needs a
    bucket not seen before; a bank handed out is never changed."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._banks: dict[int, tuple[NDArray[np.uint8], IntArray, IntArray]] = {}

    def get(self, q: IntArray, level: int) -> tuple[NDArray[np.uint8], IntArray, IntArray]:
        bank = self._banks.get(level)
        if bank is not None and np.all(bank[2][q] > 0):
            return bank
        with self._lock:
            flat, offset, size = self._banks.get(level) or (
                np.zeros(0, np.uint8),
                np.zeros(_N_BUCKETS, np.int64),
                np.zeros(_N_BUCKETS, np.int64),
            )
            new = [b for b in np.unique(q).tolist() if size[b] == 0]
            if new:
                offset, size = offset.copy(), size.copy()
                parts = [flat]
                end = flat.size
                for b in new:
                    stamps = _stamps(b, level)
                    offset[b], size[b] = end, stamps.shape[-1]
                    parts.append(stamps.ravel())
                    end += stamps.size
                flat = np.concatenate(parts)
                self._banks[level] = (flat, offset, size)
            return self._banks[level]


_N_BUCKETS = round(MAX_DIAMETER_PX / DIAMETER_STEP_PX) + 1
_STAMP_BANKS = _StampBanks()


def _draw(img: ImageU8, u: float, v: float, diameter_px: float, level: int) -> None:
    """Max-blend one blob stamp centred at (u, v) into `img`, clipped at the borders."""
    q = round(min(max(diameter_px, MIN_DIAMETER_PX), MAX_DIAMETER_PX) / DIAMETER_STEP_PX)
    stamps = _stamps(q, level)
    xi, yi = math.floor(u + 0.5), math.floor(v + 0.5)
    ix = min(int((u - xi + 0.5) * SUBPIXEL), SUBPIXEL - 1)
    iy = min(int((v - yi + 0.5) * SUBPIXEL), SUBPIXEL - 1)
    size = stamps.shape[-1]
    half = size // 2
    h, w = img.shape
    x0, y0 = xi - half, yi - half
    cx0, cy0 = max(x0, 0), max(y0, 0)
    cx1, cy1 = min(x0 + size, w), min(y0 + size, h)
    if cx0 >= cx1 or cy0 >= cy1:
        return
    roi = img[cy0:cy1, cx0:cx1]
    np.maximum(roi, stamps[iy, ix, cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0], out=roi)


# -- rig and camera from a URL ---------------------------------------------------------------------------------
def _split_url(url: str) -> tuple[str, str]:
    """`mock://paper/0` → ("paper", "0"); `mock:///x/rig.json/2` → ("/x/rig.json", "2")."""
    parts = urlsplit(url)
    if parts.scheme != "mock":
        raise ConfigError(f"camera URL {url!r} is not a mock:// URL")
    full = parts.netloc + parts.path
    rig_spec, sep, camera = full.rpartition("/")
    if not sep or not rig_spec or not camera:
        raise ConfigError(
            f"camera URL {url!r}: expected mock://<paper|ring>/<camera> or mock:///path/rig.json/<camera>"
        )
    return rig_spec, camera


def _camera_index(url: str, rig: Rig, camera: str) -> int:
    if camera.isdigit():
        index = int(camera)
        if index < len(rig):
            return index
    else:
        for i, cam in enumerate(rig.cameras):
            if cam.name == camera:
                return i
    names = ", ".join(c.name for c in rig.cameras)
    raise ConfigError(
        f"camera URL {url!r}: rig {rig.name} has no camera {camera!r} (0..{len(rig) - 1} or {names})"
    )


_OPEN_LOCK = threading.Lock()


@lru_cache(maxsize=8)
def _shared_scene(spec: str, seed: int, rate_hz: float) -> Scene:
    return get_scene(spec, seed, rate_hz)


# -- the device -----------------------------------------------------------------------------------------------
class MockCamera:
    """A `CameraDevice` that renders its frames. `open_camera(url, options)` builds one from a URL."""

    def __init__(self, url: str, renderer: MockRenderer, camera_index: int, config: MockCameraConfig) -> None:
        self._url = url
        self._renderer = renderer
        self._index = camera_index
        self._camera = renderer.rig.cameras[camera_index]
        self._config = config
        self._fps = config.fps or DEFAULT_FPS
        self._schedule = TriggerSchedule.for_fps(self._fps, config.trigger_epoch_ns)
        self._next_k: int | None = None
        self._driver_seq = 0
        self._free_run = False
        self._closed = False
        self.frames_delivered = 0
        self.frames_dropped = 0

    @property
    def info(self) -> CameraInfo:
        return CameraInfo(
            url=self._url,
            model="mvcap mock camera",
            serial=f"mock-{self._renderer.rig.name}-{self._camera.name}",
            image_size=self._camera.image_size,
            hardware_trigger=True,
            hardware_timestamps=True,
            settings=self._settings(),
        )

    @property
    def setting_ranges(self) -> dict[str, SettingRange]:
        """The bounds of `MockCameraConfig` (the mock's "device" limits); the frame rate is the trigger's."""
        why = "a mock camera exposes on the rig's software trigger schedule ([capture] fps_hz; restart to change)"
        return camera_setting_ranges("mock") | {"fps_hz": trigger_set_rate(self._fps, why)}

    def _settings(self) -> dict[str, Any]:
        r = self._renderer
        return {
            "exposure_us": r.exposure_us,
            "gain_db": r.gain_db,
            "fps": self._fps,
            "trigger_mode": "free_run" if self._free_run else "hardware",
            "scene": r.scene.name,
        }

    def _scene_frame(self, k: int) -> int:
        scene = self._renderer.scene
        sf = self._config.start_frame + round(k * scene.rate_hz / self._fps)
        return sf % scene.n_frames if self._config.loop else min(sf, scene.n_frames - 1)

    def _first_index(self) -> int:
        return self._schedule.next_index(time.monotonic_ns()) if self._config.realtime else 0

    def _wait_for(self, k: int, timeout_s: float) -> int:
        """Block until frame k has been read out; return k or, if the consumer fell behind, a newer frame."""
        exposure_ns = round(self._renderer.exposure_us * 1e3)
        got = self._schedule.wait_for(k, timeout_s, self._url, self._fps, exposure_ns, MAX_LAG_FRAMES)
        self.frames_dropped += got - k
        return got

    def grab(self, timeout_s: float = 1.0) -> Frame:
        if self._closed:
            raise DriverError(self._url, "camera is closed; open it again")
        k = self._first_index() if self._next_k is None else self._next_k
        while self._renderer.dropped(self._index, k):
            self.frames_dropped += 1
            k += 1
        if self._config.realtime:
            k = self._wait_for(k, timeout_s)
        self._next_k = k + 1
        image = self._renderer.render(self._index, self._scene_frame(k))
        image.setflags(write=False)
        t_host = time.monotonic_ns()
        frame = Frame(
            camera_id=self._camera.id,
            driver_seq=self._driver_seq,
            trigger_seq=-1 if self._free_run else k,
            t_sensor_ns=self._schedule.t_ns(k),
            t_host_ns=t_host,
            image=image,
            exposure_us=self._renderer.exposure_us,
        )
        self._driver_seq += 1
        self.frames_delivered += 1
        return frame

    def apply_settings(self, settings: dict[str, Any]) -> dict[str, Any]:
        """Apply exposure_us, gain_db, fps, trigger_mode ("hardware" | "free_run"); return the settings now."""
        known = {"exposure_us", "gain_db", "fps", "trigger_mode"}
        unknown = sorted(set(settings) - known)
        if unknown:
            raise ConfigError(f"{self._url}: unknown camera setting(s) {unknown}; known: {sorted(known)}")
        update = {k: v for k, v in settings.items() if k in ("exposure_us", "gain_db", "fps")}
        mode = settings.get("trigger_mode")
        if mode is not None and mode not in ("hardware", "free_run"):
            raise ConfigError(f"{self._url}: trigger_mode must be 'hardware' or 'free_run', not {mode!r}")
        try:  # all or nothing: nothing changes unless every value is valid
            self._config = MockCameraConfig.model_validate(self._config.model_dump() | update)
        except ValidationError as err:
            raise ConfigError(f"{self._url}: bad setting: {_first_error(err)}") from err
        if mode is not None:
            self._free_run = mode == "free_run"
        self._renderer.exposure_us = self._config.exposure_us
        self._renderer.gain_db = self._config.gain_db
        if "fps" in update:
            self._fps = self._config.fps or DEFAULT_FPS
            self._schedule = TriggerSchedule.for_fps(self._fps, self._config.trigger_epoch_ns)
            self._next_k = None
        return self._settings()

    def close(self) -> None:
        self._closed = True


def _first_error(err: ValidationError) -> str:
    first = err.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "options"
    return f"{where}: {first['msg']}"


def open_camera(url: str, options: MockCameraConfig, context: CaptureContext) -> MockCamera:
    """Opener of `drivers.registry` for `mock://<preset or rig.json>/<camera>`.

    From the `CaptureContext` it takes the frame rate, the scene, the seed and the trigger epoch, unless the
    options set them; the camera is the URL's, not the context's index.
    """
    config = with_capture_context(options, url, context)
    config = with_context(config, url, {"fps": DEFAULT_FPS, "scene": DEFAULT_SCENE, "seed": 0})
    seed = config.seed or 0
    rig_spec, camera = _split_url(url)
    # One camera at a time: cameras opening at once (a node's camera threads) would each compute the scene,
    # noise bank and stamps they share (4 threads: twice the CPU of opening one after another, at start).
    with _OPEN_LOCK:
        try:
            scene = _shared_scene(config.scene or DEFAULT_SCENE, seed, config.fps or DEFAULT_FPS)
            rig = resolve_rig(rig_spec, scene)
        except MvcapError as err:
            raise ConfigError(f"camera URL {url!r}: {err}") from err
        index = _camera_index(url, rig, camera)
        renderer = MockRenderer(
            rig,
            scene,
            seed=seed,
            noise_sigma=config.noise_sigma,
            ghosts_per_frame=config.ghosts_per_frame,
            drop_prob=config.drop_prob,
            static_reflections=config.static_reflections,
            exposure_us=config.exposure_us,
            background=config.background,
            marker_peak=config.marker_peak,
            gain_db=config.gain_db,
        )
        renderer.prepare_live(index)
    return MockCamera(url, renderer, index, config)


def list_mock_cameras() -> list[dict[str, str]]:
    """The mock cameras of the built-in rig presets (`drivers.registry.list_devices`)."""
    out = []
    for preset in PRESETS:
        for i, cam in enumerate(make_preset(preset).cameras):
            out.append({"url": f"mock://{preset}/{i}", "name": f"{preset} camera {cam.name}"})
    return out
