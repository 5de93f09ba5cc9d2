"""Offline tracking: the subsystems and the fusion run over frame sets of recorded or simulated 2D blobs, to MCAP.

Owns the offline take: reading a detections .npz into frame sets, loading a rig with automatic binocular
pairs, detecting the blobs of simulated mock frames, and `run_offline`, which tracks and records every frame
set. NOT here: argument parsing (`cli.commands.process`, `cli.commands.simulate`), the live path
(`appliance.pipeline`), the MCAP schema (`appliance.recording`).

The .npz layout is that of `multiview/*/detections_2d.npz`: `frame` (N,), `cam` (N,), `xy` (N, 2) distorted
pixels, `rate_hz`; frame sets keep the file's frame numbers.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mvcap.errors import ConfigError, DataFileError
from mvcap.geometry import Rig
from mvcap.messages import Blobs2D

if TYPE_CHECKING:
    from drivers.mock import MockRenderer
    from fusion.markerset import MarkerSet
    from fusion.rigid import RigidBodyDefinition
    from mvcap.world import Scene

FrameSets = Iterable[tuple[int, list[Blobs2D]]]
"""(frame index, one `Blobs2D` per camera) per frame set, in frame order."""


def npz_frames(path: Path) -> tuple[Iterator[tuple[int, list[Blobs2D]]], float, list[str]]:
    """The frame sets of a detections .npz, its frame rate in Hz (0 when absent) and its marker labels."""
    import numpy as np

    from mvcap.npzfile import blob_table

    frame, cam, xy, d = blob_table(path, "detections file")
    try:
        rate = float(d["rate_hz"]) if "rate_hz" in d else 0.0
    except (TypeError, ValueError) as err:
        raise DataFileError(path, f"rate_hz must be one number in Hz ({err})") from err
    labels = [str(s) for s in d["labels"]] if "labels" in d else []
    order = np.lexsort((cam, frame))
    frame, cam, xy = frame[order], cam[order], xy[order]
    cams = np.unique(cam)
    starts = np.r_[0, np.flatnonzero(np.diff(frame)) + 1]
    ends = np.r_[starts[1:], frame.size]

    def gen() -> Iterator[tuple[int, list[Blobs2D]]]:
        for s, e in zip(starts, ends, strict=True):
            f = int(frame[s])
            c = cam[s:e]
            t_ns = round(f / rate * 1e9) if rate else 0
            yield f, [Blobs2D(int(k), f, t_ns, xy[s:e][c == k]) for k in cams]

    return gen(), rate, labels


def load_rig_auto_pairs(path: str | Path, partners: int) -> Rig:
    """Load a rig; when its file names no pairs, form them by `fusion.tracker.auto_pairs` (`partners` best
    partners per camera, 0 = all pairs)."""
    from fusion.tracker import auto_pairs
    from mvcap.rigfile import load_rig

    rig = load_rig(path)
    raw = json.loads(Path(path).read_text())
    if raw.get("pairs"):
        return rig
    n = len(rig.cameras)
    pairs = auto_pairs(rig, partners=partners if partners > 0 else n - 1)
    return Rig(rig.cameras, pairs, rig.name, rig.units, rig.up_axis, {**rig.meta, "pairs": "auto"})


@dataclass(frozen=True)
class OfflineTake:
    """A recorded take ready to retrack: its frame sets, rig, marker labels, frame rate and marker size."""

    frames: FrameSets
    rig: Rig
    labels: list[str]
    rate_hz: float
    marker_diameter_mm: float
    epoch_offset_ns: int | None = None  # an MCAP source's (`RecordingReader.epoch_offset_ns`): keeps its date


def load_take(
    src: Path,
    calibration: str | None = None,
    partners: int = 0,
    fps_hz: float = 0.0,
    n_markers: int = 0,
    need_labels: bool = True,
) -> OfflineTake:
    """The take in a detections .npz or an MCAP recording (whose rig is used unless `calibration` names one).

    `fps_hz` and `n_markers` (when non-zero) override the file's frame rate and marker count; raises
    `ConfigError` naming the file when the rig, the markers (if `need_labels`: a mode that needs n) or the
    frame rate are unknown. A simulated take recorded with n unknown names its scene's markers in its metadata."""
    from appliance.recording import RecordingReader

    frames: FrameSets
    if src.suffix == ".mcap":
        reader = RecordingReader(src)
        rig = load_rig_auto_pairs(calibration, partners) if calibration else reader.rig()
        if rig is None:
            raise ConfigError(f"{src}: holds no rig; give --calibration")
        rate = fps_hz or float(reader.meta.get("rate_hz", 0.0))
        labels = list(reader.labels) or [f"M{i:02d}" for i in range(len(reader.meta.get("scene_labels", [])))]
        frames = reader.blobs_by_frame()
        diameter = reader.marker_diameter_mm
        epoch_offset_ns = reader.epoch_offset_ns
    else:
        if not calibration:
            raise ConfigError(
                "--calibration is required with a detections .npz (the rig JSON or calibration.json)"
            )
        rig = load_rig_auto_pairs(calibration, partners)
        frames, rate, labels = npz_frames(src)
        rate = fps_hz or rate
        diameter = 25.0
        epoch_offset_ns = None
    if n_markers:
        labels = labels[:n_markers] if len(labels) >= n_markers else [f"M{i:02d}" for i in range(n_markers)]
    if not labels and need_labels:
        raise ConfigError(
            f"{src}: names no markers; give --markers N (the number of markers, known in advance)"
        )
    if not rate or rate <= 0:
        raise ConfigError(f"{src}: has no frame rate; give --fps HZ")
    return OfflineTake(frames, rig, labels, rate, diameter, epoch_offset_ns)


def simulated_frames(
    renderer: MockRenderer, rig: Rig, start: int, n: int, rate_hz: float, workers: int = 0
) -> Iterator[tuple[int, list[Blobs2D]]]:
    """Frame sets of scene frames `start` … `start + n - 1`: every camera's mock image, blob-detected.
    The frame index is the scene frame, so truth lines up by frame index. `workers` > 0: detected in that
    many worker processes, the frames handed over in shared memory (`appliance.detect_pool`)."""
    from mvcap.detection import detect_blobs

    if workers > 0 and len({c.image_size for c in rig.cameras}) == 1:  # the slots hold one image size
        yield from _pooled_frames(renderer, rig, range(start, start + n), rate_hz, workers)
        return
    for k in range(n):
        f = start + k
        t_ns = round(f / rate_hz * 1e9)
        yield f, [detect_blobs(renderer.render(i, f), cam.id, f, t_ns) for i, cam in enumerate(rig.cameras)]


def _pooled_frames(
    renderer: MockRenderer, rig: Rig, frames: range, rate_hz: float, workers: int
) -> Iterator[tuple[int, list[Blobs2D]]]:
    from appliance.detect_pool import SharedFrameDetector

    w, h = rig.cameras[0].image_size
    sets = (
        (f, round(f / rate_hz * 1e9), [renderer.render(i, f) for i in range(len(rig.cameras))])
        for f in frames
    )
    with SharedFrameDetector([c.id for c in rig.cameras], (h, w), workers) as pool:
        yield from pool.detect_sets(sets)


def run_offline(
    frames: FrameSets,
    rig: Rig,
    labels: list[str],
    rate_hz: float,
    out: Path,
    mode: str,
    options: dict[str, Any],
    meta: dict[str, Any],
    marker_diameter_mm: float = 25.0,
    bodies: Sequence[RigidBodyDefinition] = (),
    markerset: MarkerSet | None = None,
    epoch_offset_ns: int | None = None,
) -> int:
    """Track every frame set and record blobs, local tracks, fused tracks, timing and the poses of `bodies`
    (`record_frame_set` and `appliance.rigid_service.BodyStage`, the live take's too; the definitions go in the
    metadata as `rigid_bodies`). With a `markerset`, fused tracks are labelled (`fusion.labeling.Labeller`,
    its time per set in the frameset stats as `labelling_ns`). A set's sensor time is its first camera's `t_ns`;
    `epoch_offset_ns` dates it (`RecordingWriter`; None: the first set is dated now). Returns the frame sets done."""
    from appliance.recording import RecordingWriter, record_frame_set
    from appliance.rigid_service import BodyStage
    from fusion.labeling import Labeller
    from fusion.tracker import Tracker
    from mvcap import kernels

    kernels.warm_up_in_background()  # no deadline offline: the reference runs until the kernels are loaded
    tracker = Tracker(
        rig, labels, mode=mode, rate_hz=rate_hz, config=options, marker_diameter_mm=marker_diameter_mm
    )
    stage = BodyStage(bodies, rate_hz)
    labeller = Labeller(markerset) if markerset is not None else None
    done = 0
    full_meta = {"rate_hz": rate_hz, "mode": mode, "options": options, **meta}
    if bodies:
        full_meta["rigid_bodies"] = [b.to_dict() for b in bodies]
    if markerset is not None:
        full_meta["markerset"] = markerset.name
    with RecordingWriter(
        out, rig, labels, marker_diameter_mm, full_meta, foxglove=True, epoch_offset_ns=epoch_offset_ns
    ) as rec:
        for frame_index, blobs in frames:
            t_ns = blobs[0].t_ns if blobs else 0
            fused = tracker.step(blobs, frame_index, t_ns)
            stats = {"t_sensor_ns": t_ns, **tracker.last_step_ns, **tracker.mode.stats()}
            if labeller is not None:
                fused = labeller.step(fused)
                stats["labelling_ns"] = labeller.last_ns
            poses = stage.step(fused, t_ns)
            record_frame_set(rec, t_ns, fused, blobs, tracker.last_local_tracks, stats, poses)
            done += 1
    return done


def scene_body_definitions(scene: Scene) -> list[RigidBodyDefinition]:
    """The rigid bodies of a mock scene (`mvcap.world.bodies`), defined from their markers at the first frame
    where all of them are present (`fusion.rigid.define_body`, origin at the centroid)."""
    import numpy as np

    from fusion.rigid import define_body
    from mvcap.world.bodies import scene_bodies

    out = []
    for b in scene_bodies(scene):
        cols = list(b.marker_indices)
        world = scene.positions_mm[:, cols]
        full = np.flatnonzero(np.isfinite(world).all(axis=(1, 2)))
        if full.size == 0:
            raise ConfigError(f"scene {scene.name}: rigid body {b.name} never shows all its markers")
        out.append(define_body(b.name, world[int(full[0])], [scene.labels[c] for c in cols]))
    return out


def recording_body_definitions(src: Path) -> list[RigidBodyDefinition]:
    """The rigid bodies a recording was tracked with (its metadata's `rigid_bodies`), none if it names none."""
    from appliance.recording import RecordingReader
    from fusion.rigid import RigidBodyDefinition

    if src.suffix != ".mcap":
        return []
    raw = RecordingReader(src).meta.get("rigid_bodies", [])
    try:
        return [RigidBodyDefinition.from_dict(d) for d in raw]
    except ConfigError as err:
        raise DataFileError(src, f"metadata rigid_bodies: {err}") from err


def labelled_take(path: str | Path) -> tuple[Any, tuple[str, ...], float, str]:
    """A labelled take's positions (F, M, 3) mm with NaN gaps, its M labels, rate (Hz) and up axis, from a C3D
    or TRC file, a tracks .npz (`xyz` metres or `xyz_mm`, with `labels`) or an MCAP recording whose fused
    tracks carry labels (rows named `ID<n>` are unlabelled and left out): the input of `mvcap markerset learn`."""
    import re

    import numpy as np

    src = Path(path)
    suffix = src.suffix.lower()
    if suffix in (".c3d", ".trc"):
        from mvcap.world.files import read_c3d, read_trc

        scene = read_c3d(str(src)) if suffix == ".c3d" else read_trc(str(src))
        return scene.positions_mm, scene.labels, scene.rate_hz, scene.up_axis
    if suffix == ".npz":
        from mvcap.npzfile import load_npz

        d = load_npz(src, "tracks file")
        if "labels" not in d or not ("xyz" in d or "xyz_mm" in d):
            raise DataFileError(src, "a labelled tracks .npz needs labels (M,) and xyz (F, M, 3) m or xyz_mm")
        xyz = d["xyz_mm"].astype(np.float64) if "xyz_mm" in d else d["xyz"].astype(np.float64) * 1000.0
        xyz[np.all(xyz == 0, axis=2)] = np.nan
        rate = float(d["rate_hz"]) if "rate_hz" in d else 0.0
        return xyz, tuple(str(s) for s in d["labels"]), rate, "z"
    if suffix != ".mcap":
        raise DataFileError(src, "a labelled take is a .c3d, .trc, tracks .npz or .mcap file")
    from appliance.recording import RecordingReader

    reader = RecordingReader(src)
    unnamed = re.compile(r"ID\d+$")
    rows: list[dict[str, Any]] = []
    names: list[str] = []
    for f in reader.fused():
        row = {}
        for lab, pos in zip(f.labels, f.p_mm, strict=False):
            if not unnamed.match(lab) and np.all(np.isfinite(pos)):
                row[lab] = pos
                if lab not in names:
                    names.append(lab)
        rows.append(row)
    if not names:
        raise DataFileError(src, "its fused tracks carry no labels (record with --markerset, or use a C3D)")
    xyz = np.full((len(rows), len(names), 3), np.nan)
    for i, row in enumerate(rows):
        for lab, pos in row.items():
            xyz[i, names.index(lab)] = pos
    rig = reader.rig()
    return xyz, tuple(names), float(reader.meta.get("rate_hz", 0.0)), rig.up_axis if rig else "z"
