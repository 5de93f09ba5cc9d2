"""`mvcap process`: run the subsystems and the fusion offline on recorded 2D blobs (an .npz or an MCAP take).

The .npz layout is that of `multiview/*/detections_2d.npz`: `frame` (N,), `cam` (N,), `xy` (N, 2) distorted
pixels, `rate_hz`; output frames keep the file's frame numbers. An MCAP recording is retracked from its raw
`/cameras/*/blobs` (its rig is used unless `--calibration` is given). When the rig names no binocular pairs,
every camera pair whose lines of sight to the volume centre are 10°–150° apart becomes a subsystem
(`--partners K` keeps each camera's K best partners instead; see `fusion.tracker.auto_pairs`).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

NAME = "process"
HELP = "retrack recorded 2D blobs (detections .npz or an MCAP recording) into fused marker tracks"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--detections", required=True, help="detections_2d.npz or a .mcap recording")
    p.add_argument("--calibration", help="rig JSON or multiview calibration.json (optional for .mcap)")
    p.add_argument("--fps", type=float, help="frame rate, Hz (default: from the file)")
    p.add_argument("--markers", type=int, help="number n of markers (default: the file's labels)")
    p.add_argument(
        "--mode",
        default="nview",
        help="fusion mode: nview (N-view, the default) or paper (Zheng et al. as published)",
    )
    p.add_argument(
        "--partners", type=int, default=0, help="auto pairs: best partners per camera (0 = all pairs)"
    )
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="tracker/fusion option, e.g. eps1_mm=30 or gate_px=8 (repeatable)")  # fmt: skip
    p.add_argument("--out", required=True, help="output .mcap")


def parse_options(items: Iterable[str]) -> dict[str, Any]:
    from mvcap.errors import ConfigError

    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"--option {item!r}: expected KEY=VALUE, e.g. eps1_mm=30")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def _npz_frames(path: Path) -> tuple[Iterator[tuple[int, list[Any]]], float, list[str]]:
    import numpy as np

    from mvcap.errors import DataFileError
    from mvcap.messages import Blobs2D

    try:
        d = np.load(path)
        frame, cam, xy = d["frame"].astype(np.int64), d["cam"].astype(np.int64), d["xy"].astype(np.float64)
    except (OSError, ValueError, KeyError) as err:
        raise DataFileError(path, f"not a detections file with frame, cam, xy ({err})") from err
    rate = float(d["rate_hz"]) if "rate_hz" in d.files else 0.0
    labels = [str(s) for s in d["labels"]] if "labels" in d.files else []
    order = np.lexsort((cam, frame))
    frame, cam, xy = frame[order], cam[order], xy[order]
    cams = np.unique(cam)
    starts = np.r_[0, np.flatnonzero(np.diff(frame)) + 1]
    ends = np.r_[starts[1:], frame.size]

    def gen() -> Iterator[tuple[int, list[Any]]]:
        for s, e in zip(starts, ends, strict=True):
            f = int(frame[s])
            c = cam[s:e]
            t_ns = round(f / rate * 1e9) if rate else 0
            yield f, [Blobs2D(int(k), f, t_ns, xy[s:e][c == k]) for k in cams]

    return gen(), rate, labels


def load_rig_auto_pairs(path: str | Path, partners: int) -> Any:
    """Load a rig; when its file names no pairs, form them by `auto_pairs`."""
    from fusion.tracker import auto_pairs
    from mvcap.geometry import Rig
    from mvcap.rigfile import load_rig

    rig = load_rig(path)
    raw = json.loads(Path(path).read_text())
    if raw.get("pairs"):
        return rig
    n = len(rig.cameras)
    pairs = auto_pairs(rig, partners=partners if partners > 0 else n - 1)
    return Rig(rig.cameras, pairs, rig.name, rig.units, rig.up_axis, {**rig.meta, "pairs": "auto"})


def run_offline(
    frames: Iterable[tuple[int, list[Any]]],
    rig: Any,
    labels: list[str],
    rate_hz: float,
    out: Path,
    mode: str,
    options: dict[str, Any],
    meta: dict[str, Any],
    marker_diameter_mm: float = 25.0,
) -> int:
    """Track every frame set and record blobs, local tracks, fused tracks and timing. Returns frames done."""
    from appliance.recording import RecordingWriter
    from fusion.tracker import Tracker

    tracker = Tracker(
        rig, labels, mode=mode, rate_hz=rate_hz, config=options, marker_diameter_mm=marker_diameter_mm
    )
    done = 0
    full_meta = {"rate_hz": rate_hz, "mode": mode, "options": options, **meta}
    with RecordingWriter(out, rig, labels, marker_diameter_mm, full_meta) as rec:
        for frame_index, blobs in frames:
            t_ns = blobs[0].t_ns if blobs else 0
            host = time.monotonic_ns()
            for b in blobs:
                rec.write_blobs(b, host, b.t_ns)
            fused = tracker.step(blobs, frame_index, t_ns)
            host2 = time.monotonic_ns()
            for lt in tracker.last_local_tracks:
                rec.write_local_tracks(lt, host2, t_ns)
            rec.write_fused(fused, host2, t_ns)
            stats = {
                "frame_index": frame_index,
                "t_sensor_ns": t_ns,
                **tracker.last_step_ns,
                **tracker.mode.stats(),
            }
            rec.write_frameset(stats, host2)
            done += 1
    return done


def run(args: argparse.Namespace) -> int:
    from appliance.recording import RecordingReader
    from mvcap.errors import ConfigError

    src = Path(args.detections)
    options = parse_options(args.option)
    if src.suffix == ".mcap":
        reader = RecordingReader(src)
        rig = load_rig_auto_pairs(args.calibration, args.partners) if args.calibration else reader.rig()
        if rig is None:
            raise ConfigError(f"{src}: holds no rig; give --calibration")
        rate = args.fps or float(reader.meta.get("rate_hz", 0.0))
        labels = list(reader.labels)
        frames: Iterable[tuple[int, list[Any]]] = reader.blobs_by_frame()
        diameter = reader.marker_diameter_mm
    else:
        if not args.calibration:
            raise ConfigError(
                "--calibration is required with a detections .npz (the rig JSON or calibration.json)"
            )
        rig = load_rig_auto_pairs(args.calibration, args.partners)
        frames, rate, labels = _npz_frames(src)
        rate = args.fps or rate
        diameter = 25.0
    if args.markers:
        labels = (
            labels[: args.markers]
            if len(labels) >= args.markers
            else [f"M{i:02d}" for i in range(args.markers)]
        )
    if not labels:
        raise ConfigError(
            f"{src}: names no markers; give --markers N (the number of markers, known in advance)"
        )
    if not rate or rate <= 0:
        raise ConfigError(f"{src}: has no frame rate; give --fps HZ")
    meta = {"source": str(src), "command": "process", "pairs": [list(p) for p in rig.pairs]}
    n = run_offline(frames, rig, labels, rate, Path(args.out), args.mode, options, meta, diameter)
    print(f"processed {n} frame sets with {len(rig.pairs)} subsystems → {args.out}")  # noqa: T201 - CLI output
    return 0
