"""Scoring fused marker tracks against truth: 3D error, CLEAR-MOT (MOTA, ID switches, fragmentations), IDF1.

Owns `score_tracks` and `Score`. Inputs are dense arrays over the frames both share: hypotheses (F, H, 3) with
NaN = no output, a (F, H) flag for predicted samples, truth (F, T, 3) with NaN = marker absent. Per frame, truth
and hypotheses are matched by the Hungarian method within `gate_mm` (CLEAR-MOT); identities are matched once over
the whole take (IDF1, Ristani et al. 2016). ID switches are counted per truth marker (a truth marker matched to a
hypothesis other than its last one); the tracked share is the coverage over truth samples. `cut_jumps` splits a
truth marker wherever it jumps farther than a threshold in one frame (a vendor label moving to another physical
marker), so that the pieces are scored as separate identities. Not here: reading recordings or truth files
(`appliance.evaluation`).
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Score:
    """The figures of one evaluation. Errors in mm over the per-frame matches; shares in [0, 1]."""

    frames: int
    truth_samples: int
    output_samples: int
    matches: int
    rmse_mm: float
    median_mm: float
    p95_mm: float
    mota: float
    idf1: float
    id_switches: int
    fragmentations: int
    false_positives: int
    misses: int
    predicted_share: float  # of the output samples, how many are predictions (class 3)
    tracked_share: float  # of the truth samples, how many a hypothesis matched
    gate_mm: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def table(self) -> str:
        rows = [
            ("frames", f"{self.frames}"),
            ("truth samples", f"{self.truth_samples}"),
            ("output samples", f"{self.output_samples}"),
            ("3D RMSE (mm)", f"{self.rmse_mm:.2f}"),
            ("3D median (mm)", f"{self.median_mm:.2f}"),
            ("3D p95 (mm)", f"{self.p95_mm:.2f}"),
            ("MOTA", f"{self.mota:.3f}"),
            ("IDF1", f"{self.idf1:.3f}"),
            ("ID switches", f"{self.id_switches}"),
            ("fragmentations", f"{self.fragmentations}"),
            ("false positives", f"{self.false_positives}"),
            ("misses", f"{self.misses}"),
            ("predicted share", f"{self.predicted_share:.3f}"),
            ("truth tracked share", f"{self.tracked_share:.3f}"),
            ("match gate (mm)", f"{self.gate_mm:g}"),
        ]
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def cut_jumps(truth_mm: FloatArray, jump_mm: float) -> FloatArray:
    """Truth (F, T, 3) with each marker cut into pieces wherever it moves > `jump_mm` between two consecutive
    frames: (F, T', 3), one column per piece (a jumping label names two physical markers, not one)."""
    truth = np.asarray(truth_mm, dtype=np.float64)
    if jump_mm <= 0 or truth.shape[0] < 2:
        return truth
    step = np.linalg.norm(np.diff(truth, axis=0), axis=2)  # (F-1, T), NaN across gaps
    cols: list[FloatArray] = []
    for t in range(truth.shape[1]):
        cuts = np.flatnonzero(step[:, t] > jump_mm) + 1
        bounds = [0, *cuts.tolist(), truth.shape[0]]
        for a, b in itertools.pairwise(bounds):
            col = np.full((truth.shape[0], 3), np.nan)
            col[a:b] = truth[a:b, t]
            if np.isfinite(col[:, 0]).any():
                cols.append(col)
    return np.stack(cols, axis=1) if cols else truth[:, :0]


def _frame_matches(
    truth: FloatArray, hyp: FloatArray, gate_mm: float
) -> tuple[NDArray[np.int64], NDArray[np.int64], FloatArray]:
    """Hungarian matches within the gate of one frame: truth indices, hypothesis indices, distances (mm)."""
    ti = np.flatnonzero(np.isfinite(truth[:, 0]))
    hi = np.flatnonzero(np.isfinite(hyp[:, 0]))
    if ti.size == 0 or hi.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0)
    d = np.linalg.norm(truth[ti][:, None] - hyp[hi][None], axis=2)
    r, c = linear_sum_assignment(np.where(d <= gate_mm, d, 1e9))
    ok = d[r, c] <= gate_mm
    return ti[r[ok]], hi[c[ok]], d[r[ok], c[ok]]


def _idf1(truth: FloatArray, hyp: FloatArray, gate_mm: float) -> float:
    """IDF1: one truth↔hypothesis identity map for the whole take maximising frames within the gate."""
    t_ok = np.isfinite(truth[..., 0])  # (F, T)
    h_ok = np.isfinite(hyp[..., 0])  # (F, H)
    n_t, n_h = int(t_ok.sum()), int(h_ok.sum())
    if n_t + n_h == 0:
        return 1.0
    co = np.zeros((truth.shape[1], hyp.shape[1]))
    for f in range(truth.shape[0]):
        ti, hi = np.flatnonzero(t_ok[f]), np.flatnonzero(h_ok[f])
        if ti.size and hi.size:
            d = np.linalg.norm(truth[f, ti][:, None] - hyp[f, hi][None], axis=2)
            co[np.ix_(ti, hi)] += d <= gate_mm
    r, c = linear_sum_assignment(-co)
    idtp = float(co[r, c].sum())
    return 2 * idtp / (n_t + n_h)


def score_tracks(
    hyp_mm: FloatArray, truth_mm: FloatArray, predicted: BoolArray | None = None, gate_mm: float = 30.0
) -> Score:
    """Score hypotheses (F, H, 3) against truth (F, T, 3) over the same F frames. `predicted` (F, H) optional."""
    hyp = np.asarray(hyp_mm, dtype=np.float64)
    truth = np.asarray(truth_mm, dtype=np.float64)
    if hyp.shape[0] != truth.shape[0]:
        raise ValueError(f"hypotheses have {hyp.shape[0]} frames, truth {truth.shape[0]}")
    pred = np.zeros(hyp.shape[:2], dtype=bool) if predicted is None else np.asarray(predicted, dtype=bool)
    last = np.full(truth.shape[1], -1)  # hypothesis last matched to each truth marker
    was_tracked = np.zeros(truth.shape[1], dtype=bool)
    ever = np.zeros(truth.shape[1], dtype=bool)
    errors: list[FloatArray] = []
    switches = frags = fp = miss = 0
    for f in range(truth.shape[0]):
        ti, hi, dist = _frame_matches(truth[f], hyp[f], gate_mm)
        errors.append(dist)
        switches += int(np.sum((last[ti] >= 0) & (last[ti] != hi)))
        last[ti] = hi
        tracked = np.zeros(truth.shape[1], dtype=bool)
        tracked[ti] = True
        present = np.isfinite(truth[f, :, 0])
        frags += int(np.sum(tracked & ~was_tracked & ever))
        was_tracked = np.where(present, tracked, was_tracked)
        ever |= tracked
        miss += int(present.sum() - ti.size)
        fp += int(np.isfinite(hyp[f, :, 0]).sum() - hi.size)
    err = np.concatenate(errors) if errors else np.zeros(0)
    n_truth = int(np.isfinite(truth[..., 0]).sum())
    out_ok = np.isfinite(hyp[..., 0])
    n_out = int(out_ok.sum())

    def stat(fn: Any) -> float:
        return float(fn(err)) if err.size else float("nan")

    return Score(
        frames=int(truth.shape[0]),
        truth_samples=n_truth,
        output_samples=n_out,
        matches=int(err.size),
        rmse_mm=stat(lambda e: np.sqrt(np.mean(e**2))),
        median_mm=stat(np.median),
        p95_mm=stat(lambda e: np.percentile(e, 95)),
        mota=1.0 - (miss + fp + switches) / n_truth if n_truth else float("nan"),
        idf1=_idf1(truth, hyp, gate_mm),
        id_switches=switches,
        fragmentations=frags,
        false_positives=fp,
        misses=miss,
        predicted_share=float((pred & out_ok).sum() / n_out) if n_out else 0.0,
        tracked_share=float(err.size / n_truth) if n_truth else float("nan"),
        gate_mm=gate_mm,
    )
