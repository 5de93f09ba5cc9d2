"""Benchmark: the post-fusion stages of issue 14 per frame set, in CPU time: marker-set labelling of a 41-marker
subject and 4 rigid bodies tracked beside it (the issue's speed target: ≤ 0.2 ms per frame set for both).

    .venv/bin/python bench/labelling.py [--frames 570]

`mvcap bench` runs it as `labelling` (every level; ~2 s). The fused frames are made from truth, as a tracker with
n unknown gives them (rows in any order, 0.5 mm noise on the subject, 0.2 mm on the bodies, a ghost per frame set): the CMU subject 85_02
(`tests/data/c3d/85_02.c3d`, its set learned on its first 2 s, labelled over the rest) and 4 bodies flying the
`drone` scene's figure-eight, 1.5 m apart, of 4 markers each at 1, 1.25, 1.5 and 1.75 × the drone's size
(57 fused markers a frame set). Only the stages are timed (`time.process_time`), not the making of the frames;
the mean over every set is the headline, beside it the first second's labelling (seeding the subject) and the
mean after it (null in a run of a second or less). The labels are scored too, so a fast wrong labeller shows. The stages run as the appliance runs them: with the
compiled kernels (`mvcap.kernels`, loaded before the clock starts; `--kernels numpy` times the NumPy reference,
which gives the same labels and poses to rounding).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from fusion.labeling import Labeller, score_labels
from fusion.markerset import learn_markerset
from fusion.rigid import RigidBodyTracker, define_body
from mvcap import kernels
from mvcap.messages import FusedFrame
from mvcap.world import get_scene
from mvcap.world.bodies import scene_bodies

FloatArray = NDArray[np.float64]
CMU = Path(__file__).resolve().parent.parent / "tests" / "data" / "c3d" / "85_02.c3d"
LEARN_FRAMES = 240  # the first 2 s at 120 Hz
RATE_HZ = 120.0
BODY_SCALES = (1.0, 1.25, 1.5, 1.75)
TARGET_MS = 0.2
FIRST_SETS = 120  # the first second in view, when the labeller seeds the subject's segments
SUBJECT_NOISE_MM = 0.5  # as tests/test_labeling.py: skin markers
BODY_NOISE_MM = 0.2  # per axis: the mock's fused markers on `drone` (its position RMS 0.13-0.18 mm)


def _bodies(n_frames: int) -> tuple[FloatArray, list[Any]]:
    """Marker positions (F, 4 × 4, 3) mm of the 4 bodies and their definitions (from their first frame)."""
    truth = scene_bodies(get_scene("drone"))[0]
    rot = Rotation.from_quat(truth.quat_xyzw[:n_frames])
    out, defs = [], []
    for i, s in enumerate(BODY_SCALES):
        local = truth.markers_body_mm * s
        p = truth.position_mm[:n_frames] + np.array([1500.0 * i, 0.0, 0.0])
        world = np.einsum("fij,kj->fki", rot.as_matrix(), local) + p[:, None, :]
        out.append(world)
        defs.append(define_body(f"body{i}", world[0]))
    return np.concatenate(out, axis=1), defs


def _frames(subject_mm: FloatArray, bodies_mm: FloatArray, first: int, seed: int = 0) -> list[FusedFrame]:
    """Fused frames of the subject and the bodies: rows shuffled, noise (`SUBJECT_NOISE_MM`, `BODY_NOISE_MM`
    per axis), one ghost each."""
    rng = np.random.default_rng(seed)
    out = []
    for f in range(first, subject_mm.shape[0]):
        subject = subject_mm[f][np.all(np.isfinite(subject_mm[f]), axis=1)]
        subject = subject + rng.normal(0.0, SUBJECT_NOISE_MM, subject.shape)
        pos = np.vstack([subject, bodies_mm[f] + rng.normal(0.0, BODY_NOISE_MM, bodies_mm[f].shape)])
        pos = np.vstack([pos, pos[rng.integers(pos.shape[0])] + rng.normal(0.0, 300.0, 3)])
        order = rng.permutation(pos.shape[0])
        n = pos.shape[0]
        ids = np.arange(n, dtype=np.int64)[order]
        out.append(
            FusedFrame(
                f, ids, tuple(f"ID{i}" for i in ids.tolist()), pos[order], np.zeros((n, 3)), np.zeros((n, 3)),
                np.zeros((n, 3)), np.ones(n, dtype=np.int8), np.ones(n, dtype=np.int16),
            )
        )  # fmt: skip
    return out


def run_labelling_bench(frames: int = 570, backend: str | None = None) -> dict[str, Any]:
    """Labelling and 4 rigid bodies per frame set, CPU ms; the labels' score beside. `backend` "numpy" or
    "numba" (default: the process's, `MVCAP_KERNELS`), its kernels loaded before the clock starts."""
    with kernels.use(backend or kernels.backend()):
        kernels.warm_up()
        return _run(frames)


def _run(frames: int) -> dict[str, Any]:
    scene = get_scene(f"c3d:{CMU}")
    last = min(LEARN_FRAMES + frames, scene.n_frames)
    markerset = learn_markerset(scene.positions_mm[:LEARN_FRAMES], scene.labels, name="cmu41")
    bodies_mm, defs = _bodies(last)
    fused = _frames(scene.positions_mm[:last], bodies_mm, LEARN_FRAMES)
    labeller, tracker = Labeller(markerset), RigidBodyTracker(defs, RATE_HZ)
    labelled, measured = [], 0
    t_label, t_bodies = np.zeros(len(fused)), np.zeros(len(fused))
    for i, f in enumerate(fused):
        t0 = time.process_time()
        out = labeller.step(f)
        t1 = time.process_time()
        poses = tracker.step(f, int(f.frame_index * 1e9 / RATE_HZ))
        t2 = time.process_time()
        t_label[i], t_bodies[i] = t1 - t0, t2 - t1
        measured += sum(p.measured for p in poses)
        labelled.append(out)
    n = max(len(fused), 1)
    score = score_labels(labelled, scene.positions_mm, scene.labels, first_frame=LEARN_FRAMES)
    ms_label, ms_bodies = 1e3 * float(t_label.sum()) / n, 1e3 * float(t_bodies.sum()) / n
    # After the first second: the subject labelled, what every later frame set costs (the seeding's search is
    # the first second's; `process_time` ticks coarser than a set, so means, not per-set percentiles).
    later = len(fused) > FIRST_SETS
    steady_label = 1e3 * float(t_label[FIRST_SETS:].mean()) if later else None
    steady_bodies = 1e3 * float(t_bodies[FIRST_SETS:].mean()) if later else None
    return {
        "frame_sets": len(fused),
        "markers_per_set": int(np.mean([len(f) for f in fused])) if fused else 0,
        "bodies": len(defs),
        "ms_per_set": ms_label + ms_bodies,
        "labelling_ms_per_set": ms_label,
        "bodies_ms_per_set": ms_bodies,
        "after_first_s_ms_per_set": steady_label + steady_bodies
        if steady_label is not None and steady_bodies is not None
        else None,
        "after_first_s_labelling_ms_per_set": steady_label,
        "after_first_s_bodies_ms_per_set": steady_bodies,
        "first_s_labelling_ms_per_set": 1e3 * float(t_label[:FIRST_SETS].mean()) if fused else None,
        "bodies_compiled_share": tracker.compiled_steps / n,
        "target_ms_per_set": TARGET_MS,
        "labels_correct": score.correct,
        "labels_wrong": score.wrong,
        "bodies_measured_share": measured / (n * len(defs)),
        "clock": "process_time (CPU)",
        "kernels": "numba" if kernels.active() else "numpy",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=570, help="frame sets after the 240 learned (default 570)")
    ap.add_argument("--kernels", choices=kernels.BACKENDS, help="numba (compiled) or numpy (the reference)")
    args = ap.parse_args()
    print(json.dumps(run_labelling_bench(args.frames, args.kernels), indent=2))


if __name__ == "__main__":
    main()
