"""Scoring a recording against truth: truth read from a scene, a C3D file or a tracks_3d.npz, lined up by frame.

Owns reading truth files into (F, M, 3) mm with NaN gaps (`load_truth`) and `evaluate_recording`: truth frame i
is compared with the recording's frame_index i (simulate and process keep the source's frame numbers); also the
rigid bodies' and the labels' scores, and a take's uncertain moments (`uncertain_moments`).
NOT here: the metrics themselves (`fusion.scoring`), the command line (`cli.commands.evaluate`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.scoring import Score
from mvcap.errors import DataFileError

FloatArray = NDArray[np.float64]


def load_truth(spec: str, seed: int = 0) -> FloatArray:
    """Truth positions (F, M, 3) in mm, NaN = absent, indexed by frame number, from `scene:NAME`, a .c3d or a
    tracks .npz (`xyz_mm`, or `xyz` in metres as multiview's tracks_3d.npz)."""
    if spec.startswith("scene:"):
        from mvcap.world import get_scene

        positions: FloatArray = get_scene(spec[len("scene:") :], seed).positions_mm
        return positions
    path = Path(spec)
    if not path.is_file():
        raise DataFileError(path, "no such truth file (give scene:NAME, a .c3d or a tracks_3d.npz)")
    if path.suffix.lower() == ".c3d":
        from mvcap.world.files import open_c3d

        pts = np.asarray(open_c3d(path)["data"]["points"][:3], dtype=np.float64).transpose(2, 1, 0)
        pts[np.all(pts == 0, axis=2)] = np.nan
        return pts
    from mvcap.npzfile import load_npz

    d = load_npz(path, "tracks file")
    key, scale = ("xyz_mm", 1.0) if "xyz_mm" in d else ("xyz", 1000.0)  # multiview tracks_3d.npz is in metres
    if key not in d or d[key].ndim != 3 or d[key].shape[2] != 3:
        got = f"{key} {d[key].shape}" if key in d else f"only {', '.join(sorted(d)) or 'no arrays'}"
        raise DataFileError(path, f"has {got}: a tracks file needs xyz (F, M, 3) in metres or xyz_mm in mm")
    try:
        xyz_mm: FloatArray = d[key].astype(np.float64) * scale
    except (TypeError, ValueError) as err:
        raise DataFileError(path, f"{key} must be numbers ({err})") from err
    return xyz_mm


def evaluate_recording(
    recording: str | Path,
    truth_spec: str,
    gate_mm: float = 30.0,
    include_predicted: bool = True,
    cut_jumps_mm: float = 0.0,
) -> Score:
    """Score the fused tracks of `recording` against the truth `truth_spec` (see `load_truth`; a scene is
    generated with the recording's seed). `cut_jumps_mm` > 0: a truth label is cut into separate identities
    wherever it jumps farther in one frame (`fusion.scoring.cut_jumps`)."""
    from appliance.export import fused_arrays
    from appliance.recording import RecordingReader
    from fusion.scoring import cut_jumps, score_tracks
    from mvcap.messages import MarkerClass

    frames, points, classes, _labels, _rate = fused_arrays(recording, include_predicted=include_predicted)
    seed = int(RecordingReader(recording).meta.get("seed", 0))
    truth = load_truth(truth_spec, seed)
    inside = (frames >= 0) & (frames < truth.shape[0])
    if not inside.any():
        raise DataFileError(
            Path(recording), f"no frame of the recording lies within the truth's {truth.shape[0]} frames"
        )
    return score_tracks(
        points[inside],
        cut_jumps(truth[frames[inside]], cut_jumps_mm),
        classes[inside] == MarkerClass.PREDICTED,
        gate_mm=gate_mm,
    )


SEEN_GATE_MM = 5.0  # a body marker counts as seen when a measured fused marker lies this close to its truth
GROSS_MM = 20.0  # a measured pose farther than this from its truth is a gross error (or a swap)


@dataclass(frozen=True)
class BodyScore:
    """One rigid body scored against its truth pose (`mvcap.world.bodies`).

    `position_rms_mm` and `rotation_rms_deg` over the frames where the pose was measured; `availability` the
    share of the frames with ≥ 3 of its markers seen (`seen3_frames`: a measured fused marker within
    `SEEN_GATE_MM` of each) in which the pose was measured; `gross_errors` measured frames farther than
    `GROSS_MM` from the truth; `swaps` the runs of frames in which the pose sat nearer another body's truth
    than its own (so was that body's)."""

    name: str
    frames: int
    measured_frames: int
    seen3_frames: int
    available_frames: int
    position_rms_mm: float
    rotation_rms_deg: float
    position_max_mm: float
    rotation_max_deg: float
    gross_errors: int
    swaps: int

    @property
    def availability(self) -> float:
        return self.available_frames / self.seen3_frames if self.seen3_frames else math.nan

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "availability": self.availability}


def body_scores_table(scores: Sequence[BodyScore]) -> str:
    """The body scores as a plain-text table."""
    head = f"{'body':<12}{'pos RMS mm':>11}{'max':>7}{'rot RMS °':>10}{'max':>7}{'avail ≥3':>10}{'swaps':>7}{'gross':>7}"
    lines = [head]
    for s in scores:
        lines.append(
            f"{s.name:<12}{s.position_rms_mm:>11.3f}{s.position_max_mm:>7.2f}{s.rotation_rms_deg:>10.3f}"
            f"{s.rotation_max_deg:>7.2f}{100 * s.availability:>9.2f}%{s.swaps:>7d}{s.gross_errors:>7d}"
        )
    return "\n".join(lines)


def _truth_def_poses(definition: Any, truth: Any, labels: Sequence[str]) -> tuple[FloatArray, FloatArray]:
    """The truth pose of the definition's frame per frame: rotations (F, 3, 3), positions (F, 3). The fixed offset between the definition's frame and the
    scene's body frame is the Kabsch fit of one onto the other (markers matched by label, else by order)."""
    from scipy.spatial.transform import Rotation

    from mvcap.geometry import kabsch

    cols = list(truth.marker_indices)
    if definition.marker_labels and all(lab in labels for lab in definition.marker_labels):
        order = [cols.index(labels.index(lab)) for lab in definition.marker_labels]
    else:
        order = list(range(len(cols)))
    rx, tx, _ = kabsch(definition.markers_mm, truth.markers_body_mm[order])
    rt = Rotation.from_quat(truth.quat_xyzw).as_matrix()
    r_def = rt @ rx
    p_def = rt @ tx + truth.position_mm
    return r_def, p_def


def evaluate_bodies(recording: str | Path, truth_spec: str) -> list[BodyScore]:
    """Score the rigid-body poses of `recording` (`/rigid_body/<name>`) against the truth poses of the scene
    `truth_spec` (`scene:NAME`, a scene of `mvcap.world.bodies`), body by body, by name."""
    from scipy.spatial.transform import Rotation

    from appliance.offline import recording_body_definitions
    from appliance.recording import RecordingReader
    from mvcap.messages import MarkerClass
    from mvcap.world import get_scene
    from mvcap.world.bodies import scene_bodies

    path = Path(recording)
    if not truth_spec.startswith("scene:"):
        raise DataFileError(
            path, f"rigid bodies are scored against a mock scene (scene:NAME), not {truth_spec}"
        )
    reader = RecordingReader(path)
    scene = get_scene(truth_spec[len("scene:") :], int(reader.meta.get("seed", 0)))
    truths = {b.name: b for b in scene_bodies(scene)}
    definitions = {d.name: d for d in recording_body_definitions(path)}
    poses: dict[str, dict[int, Any]] = {}
    for pose in reader.bodies():
        poses.setdefault(pose.name, {})[pose.frame_index] = pose
    names = [n for n in definitions if n in truths and n in poses]
    if not names:
        raise DataFileError(
            path, f"has no rigid-body poses of the bodies of {truth_spec} ({', '.join(truths)})"
        )
    fused = {f.frame_index: f for f in reader.fused()}
    ref = {n: _truth_def_poses(definitions[n], truths[n], scene.labels) for n in names}
    scores = []
    for n in names:
        r_def, p_def = ref[n]
        truth_now = scene.positions_mm[:, list(truths[n].marker_indices)]
        pos_err, rot_err, swap_frames = [], [], []
        seen3 = available = gross = 0
        frames = sorted(f for f in poses[n] if 0 <= f < scene.n_frames)
        for f in frames:
            pose = poses[n][f]
            fr = fused.get(f)
            seen = 0
            if fr is not None:
                ok = np.isfinite(fr.p_mm).all(axis=1) & (fr.marker_class != MarkerClass.PREDICTED)
                pts = fr.p_mm[ok]
                if pts.size:
                    d = np.linalg.norm(truth_now[f][:, None, :] - pts[None], axis=2)
                    seen = int(np.sum(np.nanmin(np.where(np.isfinite(d), d, np.inf), axis=1) < SEEN_GATE_MM))
            measured = pose.measured
            seen3 += seen >= 3
            available += seen >= 3 and measured
            if not measured:
                continue
            e = float(np.linalg.norm(pose.p_mm - p_def[f]))
            pos_err.append(e)
            r_est = Rotation.from_quat(pose.q_xyzw).as_matrix()
            rot_err.append(
                float(np.degrees(np.linalg.norm(Rotation.from_matrix(r_est @ r_def[f].T).as_rotvec())))
            )
            gross += e > GROSS_MM
            others = [float(np.linalg.norm(pose.p_mm - ref[m][1][f])) for m in names if m != n]
            swap_frames.append(e > GROSS_MM and bool(others) and min(others) < e)
        pe, re = np.asarray(pos_err), np.asarray(rot_err)
        runs = int(np.sum(np.diff(np.r_[0, np.asarray(swap_frames, dtype=int)]) == 1)) if swap_frames else 0
        nan = pe.size == 0
        scores.append(
            BodyScore(
                name=n,
                frames=len(frames),
                measured_frames=len(pos_err),
                seen3_frames=seen3,
                available_frames=available,
                position_rms_mm=math.nan if nan else float(np.sqrt(np.mean(pe**2))),
                rotation_rms_deg=math.nan if nan else float(np.sqrt(np.mean(re**2))),
                position_max_mm=math.nan if nan else float(pe.max()),
                rotation_max_deg=math.nan if nan else float(re.max()),
                gross_errors=gross,
                swaps=runs,
            )
        )
    return scores


def load_truth_labels(spec: str, seed: int = 0) -> tuple[str, ...]:
    """The marker names (M) of a truth spec (`load_truth`): a scene's labels, a C3D's POINT:LABELS or a tracks
    .npz's `labels`."""
    if spec.startswith("scene:"):
        from mvcap.world import get_scene

        return get_scene(spec[len("scene:") :], seed).labels
    path = Path(spec)
    if path.suffix.lower() == ".c3d":
        from mvcap.world.files import read_c3d

        return read_c3d(str(path)).labels
    from mvcap.npzfile import load_npz

    d = load_npz(path, "tracks file")
    if "labels" not in d:
        raise DataFileError(path, "has no labels: scoring labels needs the truth's marker names")
    return tuple(str(s) for s in d["labels"])


def evaluate_labels(
    recording: str | Path,
    truth_spec: str,
    gate_mm: float = 30.0,
    first_frame: int = 0,
    seed: int = 0,
    cut_jumps_mm: float = 0.0,
) -> Any:
    """The labels of a recording's fused tracks against named truth (`fusion.labeling.score_labels`): shares
    of fused samples correctly, wrongly and not labelled, from frame `first_frame` on (`cut_jumps_mm` > 0: each
    truth label only up to its first jump)."""
    from appliance.recording import RecordingReader
    from fusion.labeling import score_labels

    truth = load_truth(truth_spec, seed)
    names = load_truth_labels(truth_spec, seed)
    return score_labels(RecordingReader(recording).fused(), truth, names, gate_mm, first_frame, cut_jumps_mm)


def uncertain_moments(recording: str | Path) -> list[tuple[int, int, int, str]]:
    """Runs of frames in which a marker was flagged uncertain (the tracker chose between close hypotheses):
    (first frame, last frame, ID, label), sorted. Needs no truth."""
    from appliance.recording import RecordingReader

    open_runs: dict[int, list[Any]] = {}
    done: list[tuple[int, int, int, str]] = []
    for f in RecordingReader(recording).fused():
        if len(f.uncertain) != len(f):
            continue
        flagged = {
            int(i): lab
            for i, lab, u in zip(f.ids.tolist(), f.labels, f.uncertain.tolist(), strict=False)
            if u
        }
        for i in list(open_runs):
            if i not in flagged:
                a, b, lab = open_runs.pop(i)
                done.append((a, b, i, lab))
        for i, lab in flagged.items():
            run = open_runs.setdefault(i, [f.frame_index, f.frame_index, lab])
            run[1] = f.frame_index
    done += [(a, b, i, lab) for i, (a, b, lab) in open_runs.items()]
    return sorted(done)


def recorded_body_scores(recording: str | Path, truth_spec: str) -> list[BodyScore]:
    """`evaluate_bodies` when the take has body poses (`/rigid_body/...`) and the truth is a scene with bodies,
    else []."""
    from appliance.recording import RecordingReader
    from mvcap.world import get_scene
    from mvcap.world.bodies import scene_bodies

    if not truth_spec.startswith("scene:"):
        return []
    counts = RecordingReader(recording).channel_counts()
    if not any(topic.startswith("/rigid_body/") for topic in counts):
        return []
    if not scene_bodies(get_scene(truth_spec[len("scene:") :])):
        return []
    return evaluate_bodies(recording, truth_spec)
