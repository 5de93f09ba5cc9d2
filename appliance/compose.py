"""The composition root: `build_appliance(config)` builds the running appliance's services from one `AppConfig`.

Owns choosing and wiring the parts (the tracking setup, the capture system the config names — capture-node
processes or in-process threads —, the fusion pipeline thread, the trigger box, the live bus, the recordings
folder, calibration) into services with one job each, and `Appliance`, the container the web layer receives:
`start()` opens everything and tells systemd READY=1 once every camera tried to open; `close()` finalises the
take being recorded and stops the rest. Test doubles (opener, detector, tracker, writer factory) are injected
here and never change the architecture: an opener or detector needs `capture.workers = "threads"`.
NOT here: what each service does (`appliance.capture_service`, `take_service`, `status`, `live_service`,
`calibration_service`), HTTP (`web`), the command line (`cli`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from appliance import sdnotify
from appliance.bus import Bus
from appliance.calibration_service import CalibrationService
from appliance.capture import CameraSpec, Capture, CaptureSystem, DetectionByCamera, Detector, Opener
from appliance.capture_service import CaptureService
from appliance.cluster.centre import ClusterCapture
from appliance.config import AppConfig
from appliance.ground_service import GroundService
from appliance.live_service import LiveService
from appliance.masks import STATE_FILE as MASKS_FILE
from appliance.masks import MaskService, MaskSet, load_saved_masks
from appliance.outputs import Output, build_outputs
from appliance.pipeline import Fuser, LiveFrame, Pipeline
from appliance.review import ReviewService
from appliance.rigid_service import STATE_FILE, BodyStage, RigidBodyService, definitions_from_config
from appliance.status import StatusService
from appliance.take_service import TakeService, WriterFactory
from appliance.takes import TakeStore, Writer
from appliance.tracking_setup import ActiveSetup, TrackingSetup, build_setup
from appliance.trigger_monitor import TriggerMonitor
from fusion import assignment
from mvcap import kernels
from mvcap.errors import ConfigError
from mvcap.geometry import Rig
from mvcap.messages import Blobs2D, Frame

log = logging.getLogger(__name__)

__all__ = ["Appliance", "build_appliance", "default_detector", "default_tracker", "default_writer_factory"]


def default_detector(
    config: AppConfig,
    setup: TrackingSetup,
    masks: MaskSet | None = None,
    thresholds: Callable[[int], int | None] | None = None,
) -> Detector:
    """Blob detection with the config's `[detection]` settings, camera ids from the rig, each camera's
    reflection mask from `masks` and its threshold setting from `thresholds(camera_index)` (both read per frame,
    so a change applies from the next frame)."""
    from mvcap.detection import DetectionConfig, detect_blobs

    by_camera = DetectionByCamera(DetectionConfig(**config.detection.as_kwargs()))
    camera_ids = [cam.id for cam in setup.rig.cameras]
    mask_set = masks or MaskSet(len(camera_ids))
    threshold = thresholds or (lambda _i: None)

    def detect(camera_index: int, frame: Frame, frame_index: int) -> Blobs2D:
        return detect_blobs(
            frame.image, camera_ids[camera_index], frame_index, frame.t_sensor_ns,
            by_camera.config(threshold(camera_index)), mask_set.get(camera_index),
        )  # fmt: skip

    return detect


def default_tracker(config: AppConfig, setup: TrackingSetup) -> Fuser:
    """The tracker of `[fusion]` for the setup's rig and labels; its fused markers labelled by `[fusion]
    markerset` when set (`fusion.labeling.LabelledTracker`)."""
    from fusion.tracker import Tracker

    tracker = Tracker(
        setup.rig,
        list(setup.labels),
        mode=config.fusion.mode,
        rate_hz=config.capture.fps_hz,
        config=dict(config.fusion.options),
        marker_diameter_mm=setup.marker_diameter_mm,
    )
    if config.fusion.markerset is None:
        return tracker
    from fusion.labeling import LabelledTracker, Labeller
    from fusion.markerset import load_markerset

    return LabelledTracker(tracker, Labeller(load_markerset(config.fusion.markerset)))


def default_writer_factory(path: Path, meta: dict[str, Any], setup: TrackingSetup) -> Writer:
    """A take's MCAP writer (`appliance.recording.RecordingWriter`) for the setup in use at its start, dated by
    the monotonic → Unix-epoch offset read as it opens (the sensor times are monotonic)."""
    from appliance.clock import monotonic_epoch_offset_ns
    from appliance.recording import RecordingWriter

    return RecordingWriter(
        path, setup.rig, list(setup.labels), setup.marker_diameter_mm, meta, foxglove=True,
        epoch_offset_ns=monotonic_epoch_offset_ns(),
    )  # fmt: skip


def build_capture(
    config: AppConfig,
    setup: TrackingSetup,
    opener: Opener | None = None,
    detector: Detector | None = None,
    masks: MaskSet | None = None,
) -> Capture:
    """The capture system `capture.workers` names: capture-node processes ("process") or threads ("threads").

    Capture nodes open cameras by URL and detect with `[detection]` in their own process, so an injected
    opener or detector (test doubles) needs `workers = "threads"`; asking for both is a `ConfigError`.
    """
    from appliance.camera_state import SETTINGS_FILE, load_saved_settings
    from drivers.base import CaptureContext
    from drivers.registry import open_camera

    cap = config.capture
    saved = load_saved_settings(
        config.recording.resolved_state_folder() / SETTINGS_FILE, [c.url for c in config.cameras]
    )  # kept with PATCH /cameras/{id}?persist=true: over the config's
    from mvcap.detection import DetectionConfig

    threshold = DetectionConfig(**config.detection.as_kwargs()).threshold  # each camera's own from here
    specs = [
        CameraSpec(
            c.url,
            c.backend_options(),
            {"threshold": threshold, **c.settings.model_dump(exclude_none=True), **saved[i]},
            CaptureContext(camera_index=i, fps_hz=cap.fps_hz, scene=config.scene, seed=config.seed),
        )
        for i, c in enumerate(config.cameras)
    ]
    if config.cluster is not None:  # the cameras run on capture nodes on other hosts (`mvcap node`)
        if opener is not None or detector is not None:
            raise ConfigError(
                "config: [cluster]: the cameras run on capture nodes, not with an injected opener"
            )
        ids = [cam.id for cam in setup.rig.cameras]
        return ClusterCapture(
            specs, cap.fps_hz, ids, config.cluster, deadline_ms=cap.set_deadline_ms, queue_size=cap.queue_size
        )
    if cap.workers == "process":
        injected = [name for name, v in (("opener", opener), ("detector", detector)) if v is not None]
        if injected:
            raise ConfigError(
                f"config: capture.workers: 'process' runs the cameras in capture-node processes, which cannot "
                f"use an injected {' and '.join(injected)}; set capture.workers = 'threads'"
            )
        from appliance.cluster.local import LocalCluster
        from appliance.nodes import NodeProcessOptions, ProcessCapture

        node_capture = LocalCluster if cap.transport == "zenoh" else ProcessCapture
        options = NodeProcessOptions(
            deadline_ms=cap.set_deadline_ms,
            queue_size=cap.queue_size,
            switch_interval_s=cap.gil_switch_interval_us / 1e6,
            detect_threads=cap.detect_threads,
            nodes=cap.nodes,
            grab_timeout_s=cap.grab_timeout_s,
            failures_before_reconnect=cap.failures_before_reconnect,
            backoff_s=cap.reconnect_backoff_s,
            backoff_max_s=cap.reconnect_backoff_max_s,
        )
        camera_ids = [cam.id for cam in setup.rig.cameras]
        return node_capture(specs, cap.fps_hz, camera_ids, config.detection.as_kwargs(), options, masks)
    system = CaptureSystem(
        specs,
        cap.fps_hz,
        opener or open_camera,
        None,
        deadline_ms=cap.set_deadline_ms,
        queue_size=cap.queue_size,
        grab_timeout_s=cap.grab_timeout_s,
        failures_before_reconnect=cap.failures_before_reconnect,
        backoff_s=cap.reconnect_backoff_s,
        backoff_max_s=cap.reconnect_backoff_max_s,
    )
    if cap.detect_in_capture_threads:
        system.detector = detector or default_detector(config, setup, masks, system.threshold)
    return system


def _unsynchronised_reason(config: AppConfig) -> str:
    """Why the cameras are not hardware-synchronised without a trigger box (from their backends' sync)."""
    from drivers.base import unsynchronised_reason
    from drivers.registry import camera_sync_source

    return unsynchronised_reason([camera_sync_source(c.url) for c in config.cameras])


class Appliance:
    """The running appliance: its services and their lifecycle. Built by `build_appliance`.

    `capture`, `takes`, `calibration`, `status`, `live`, `rigid_bodies`, `masks`, `review` and `ground` are what the REST API and the
    WebSocket call; `config` is the configuration it runs (read once, never changed).
    """

    def __init__(
        self,
        config: AppConfig,
        *,
        capture: CaptureService,
        takes: TakeService,
        calibration: CalibrationService,
        status: StatusService,
        live: LiveService,
        pipeline: Pipeline,
        trigger: TriggerMonitor,
        store: TakeStore,
        rigid_bodies: RigidBodyService,
        masks: MaskService,
        review: ReviewService,
        ground: GroundService,
        outputs: Sequence[Output] = (),
    ) -> None:
        self.config = config
        self.ground = ground
        self.masks = masks
        self.review = review
        self.rigid_bodies = rigid_bodies
        self.capture = capture
        self.takes = takes
        self.calibration = calibration
        self.status = status
        self.live = live
        self._pipeline = pipeline
        self._trigger = trigger
        self._store = store
        self._outputs = tuple(outputs)
        self._starting: threading.Thread | None = None
        self._start_error: BaseException | None = None
        self._started = threading.Event()  # `start()` returned: the web server's lifespan goes on to serve

    @property
    def token(self) -> str | None:
        """The API token mutating requests must carry, or None when none is configured."""
        t = self.config.server.token
        return t.get_secret_value() if t is not None else None

    def start_in_background(self, open_timeout_s: float = 15.0) -> None:
        """`start` on a thread now, so that the cameras open and the first frame sets fuse while the caller goes
        on (`mvcap run` imports the web server meanwhile); the next `start()` waits for it and raises its error."""

        def run() -> None:
            try:
                self._start(open_timeout_s)
            except BaseException as err:  # handed to `start()`, which raises it
                self._start_error = err

        self._starting = threading.Thread(target=run, name="appliance-start", daemon=True)
        self._starting.start()

    def start(self, open_timeout_s: float = 15.0) -> None:
        """Open everything; READY=1 goes to systemd once every camera tried to open. After
        `start_in_background`, waits for that start instead (and raises what it raised)."""
        starting, self._starting = self._starting, None
        try:
            if starting is None:
                self._start(open_timeout_s)
                return
            starting.join()
            err, self._start_error = self._start_error, None
            if err is not None:
                raise err
        finally:
            self._started.set()

    def _start(self, open_timeout_s: float) -> None:
        self._store.ensure()
        self._store.mark_interrupted(active=set())
        self._pipeline.start()
        self._trigger.start()
        if self.config.capture.autostart:
            self.capture.start()
            # Imported while the cameras open, on a thread (not holding up READY=1 and the server): the first
            # sets' births need it (~0.5 s of CPU), and the fusion thread waits for it there.
            threading.Thread(target=assignment.load, name="mvcap-import-assignment", daemon=True).start()
        # In the background once the first frame set is fused and the server serves (the capture nodes load their
        # own); fusion runs the NumPy reference until then: loading them (a second of CPU) at start held up the
        # first fused frame set, and then the server's URL.
        if kernels.is_cached():
            self._warm_up_after_first_set()
        else:
            kernels.warm_up_before_live()  # says that it compiles, in the background
        if self.config.capture.autostart and not self.capture.wait_first_attempts(open_timeout_s):
            log.warning("not every camera answered within %.0f s; continuing", open_timeout_s)
        for output in self._outputs:  # QTM RT, OSC, Foxglove (appliance.outputs), when configured
            output.start()
        n = len(self.config.cameras)
        sdnotify.notify(f"READY=1\nSTATUS={self.capture.connected_count()}/{n} cameras connected")

    def _warm_up_after_first_set(self, wait_s: float = 5.0) -> None:
        """Load the cached kernels on a thread once the first frame set is fused and `start()` has returned, or
        after `wait_s`."""
        pipeline, started = self._pipeline, self._started

        def run() -> None:
            end = time.monotonic() + wait_s
            while (pipeline.metrics.fused == 0 or not started.is_set()) and time.monotonic() < end:
                time.sleep(0.02)
            kernels.warm_up()

        threading.Thread(target=run, name="mvcap-kernels-warm-up", daemon=True).start()

    def close(self) -> None:
        """Finalise the take, stop capture and the pipeline. Safe to call twice."""
        starting = self._starting
        if starting is not None:  # a `start_in_background` still opening the cameras: let it finish first
            starting.join()
        sdnotify.notify("STOPPING=1")
        for output in self._outputs:
            output.close()
        self.takes.close()
        self.capture.shutdown()
        self._pipeline.stop()
        if self._pipeline.is_alive():
            self._pipeline.join(1.0)  # it checks the stop flag every set; SIGTERM's whole budget is 3 s
        self._trigger.stop()


def applied_rig_path(config: AppConfig) -> Path:
    """Where `/calibration/apply` saves the rig it makes live: the state folder, not the recordings folder."""
    return config.recording.resolved_state_folder() / "rig-applied.json"


def build_appliance(
    config: AppConfig,
    *,
    setup: TrackingSetup | None = None,
    opener: Opener | None = None,
    detector: Detector | None = None,
    tracker: Fuser | None = None,
    writer_factory: WriterFactory | None = None,
) -> Appliance:
    """The appliance for `config`. The keyword arguments replace one part each (tests, tools); the capture
    architecture still comes from `config.capture.workers` alone (see `build_capture`)."""
    active = ActiveSetup(setup or build_setup(config))
    current = active.current
    mask_file = config.recording.resolved_state_folder() / MASKS_FILE
    saved_masks = load_saved_masks(mask_file, len(config.cameras))
    mask_set = MaskSet(
        len(config.cameras), saved_masks if saved_masks is not None else [c.mask_px for c in config.cameras]
    )
    capture = build_capture(config, current, opener, detector, mask_set)
    detects_in_capture = (
        config.cluster is not None
        or config.capture.workers == "process"
        or config.capture.detect_in_capture_threads
    )
    thresholds = capture.threshold if isinstance(capture, CaptureSystem) else None  # nodes detect themselves
    bus: Bus[LiveFrame] = Bus(config.server.live_queue_size)
    bodies = BodyStage(rate_hz=config.capture.fps_hz)  # rigid bodies after fusion; defined below
    pipeline = Pipeline(
        capture.assembler,
        tracker or default_tracker(config, current),
        bus.publish,
        None if detects_in_capture else (detector or default_detector(config, current, mask_set, thresholds)),
        max_set_age_ns=config.capture.max_set_age_ns(),
        deadline_ns=round(config.capture.set_deadline_ms * 1e6),
        bodies=bodies,
    )
    state_file = config.recording.resolved_state_folder() / STATE_FILE
    rigid_bodies = RigidBodyService(bodies, pipeline, definitions_from_config(config), state_file)
    make_writer = writer_factory or default_writer_factory

    def writer_with_bodies(path: Path, meta: dict[str, Any], setup: TrackingSetup) -> Writer:
        """The take's writer, its metadata naming the rigid bodies tracked at its start (for retracking)."""
        return make_writer(path, {**meta, "rigid_bodies": [b.to_dict() for b in bodies.bodies]}, setup)

    store = TakeStore(config.recording.resolved_folder())
    applied_rig_path(config)  # a state folder that is the recordings folder is refused here
    lock = threading.RLock()  # capture and take transitions, one at a time
    workers = "cluster" if config.cluster is not None else config.capture.workers
    from appliance.camera_state import SETTINGS_FILE

    capture_service = CaptureService(
        capture, pipeline, active, workers, lock, config.recording.resolved_state_folder() / SETTINGS_FILE
    )
    takes = TakeService(
        config.recording,
        store,
        capture_service,
        pipeline,
        active,
        writer_with_bodies,
        lock,
    )
    trigger = TriggerMonitor(config)

    def apply_rig(rig: Rig) -> None:
        """Make `rig` the live rig: saved as `rig-applied.json` in the state folder (never among the takes),
        fused from the next frame set on, and written into the takes that start after this."""
        from mvcap.rigfile import save_rig

        path = applied_rig_path(config)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(
                f"state folder {path.parent}: cannot create it ({err.strerror}); set recording.state_folder"
            ) from err
        save_rig(rig, path)
        new = active.apply_rig(rig)
        if tracker is None:  # an injected tracker is the caller's to keep
            pipeline.replace_tracker(default_tracker(config, new))
        log.info("rig %s applied live (saved to %s)", rig.name, path)

    from calibration.report import QualityThresholds

    calibration = CalibrationService(
        current.rig,
        on_apply=apply_rig,
        thresholds=QualityThresholds(**config.calibration.thresholds.model_dump()),
    )
    pipeline.frameset_observers.append(calibration.add_frameset)
    masks = MaskService(mask_set, current.rig, mask_file)
    pipeline.frameset_observers.append(masks.add_frameset)
    ground = GroundService(lambda: active.current.rig, apply_rig)
    pipeline.frameset_observers.append(ground.add_frameset)
    live = LiveService(bus, pipeline)
    outputs = build_outputs(
        config,
        live=live,
        pipeline=pipeline,
        capture=capture_service,
        takes=takes,
        setup=active,
        bodies=lambda: bodies.bodies,
    )
    return Appliance(
        config,
        capture=capture_service,
        takes=takes,
        calibration=calibration,
        status=StatusService(
            capture_service,
            takes,
            pipeline,
            trigger,
            bus,
            active,
            _unsynchronised_reason(config),
            detects_in_fusion_thread=not detects_in_capture,
            cluster=capture.status if isinstance(capture, ClusterCapture) else None,
        ),
        live=live,
        pipeline=pipeline,
        trigger=trigger,
        store=store,
        rigid_bodies=rigid_bodies,
        masks=masks,
        review=ReviewService(active, takes),
        ground=ground,
        outputs=outputs,
    )
