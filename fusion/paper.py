"""The `paper` fusion mode: Zheng et al.'s fusion centre, Steps 1–9 of §III.C, faithful to the paper.

Owns `PaperFusion` and `PaperConfig`. Per frame set it predicts every marker (Step 1, Eq. 2), classifies the n
known markers into the paper's five classes, fuses subsystem tracks (class 1), builds temporary pairs from any two
cameras in the right state (class 2, cross line), stands in the prediction (class 3), associates new local tracks
by nearest neighbour with the gates ε1 (to fused markers, Eq. 9) and ε2 (to unresolved ones, Eq. 10), averages
with uniform weights (Eq. 11), updates the α-β filter (Eqs. 3–7) and feeds the global IDs and fused positions
back to the subsystems (Step 9; class 5 markers are the occluded local tracks carried by that feedback).

The paper leaves these open; the choices (also in docs/fusion.md):
- ε2 = r_marker + k·|Δp̂| (Δp̂ the Eq. 3 predictive error, k = `eps2_k`), bounded by `eps2_max_mm` for a new
  track not yet confirmed and by `reid_max_mm` for a confirmed one (a long-lost marker coming back);
- class 3 keeps its ID (n is fixed, Table III re-identifies a marker hidden 0.6 s): a marker predicted longer
  than `max_predict_s` is output as a gap, but its ID stays reserved and Step 6 re-identifies it;
- the class 3 prediction is Eq. (2) damped: v̂ relaxes towards the markers' common velocity (median of the
  class 1 markers) and â towards zero; the removed motion is added to Δv, Δa so ε2 still widens (`fusion.filter`);
- acquisition: a new track that no marker claims takes a never-used ID only when `min_support` subsystems agree
  on it within ε1 or it has been new for `confirm_frames` frames; otherwise it waits, or once every ID has a
  state and no unresolved marker is near it, it is "an invalid marker" fed back as `GHOST_ID`;
- Step 6 decides per physical marker (new tracks of all subsystems grouped within ε1), one-to-one in order of
  increasing distance (Hungarian), and waits up to `wait_frames` while two candidates are within `ambiguity_mm`;
- the space-time constraint (§III.B.1): a subsystem track whose position leaves the gate max(ε1, ε2) around the
  marker's prediction loses its global ID and is treated as new (this corrects a subsystem's ID swap); and
  two IDs whose tracks stand at one place (within ε1) are one marker: the ID with the nearer prediction keeps it;
  and a subsystem holds each ID on one local track only (`_one_row_per_id`, before Step 2 and in Step 9).

Not here: 2D tracking and triangulation in the subsystems (`fusion.subsystem`), the filter (`fusion.filter`).
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.filter import AlphaBetaFilter, FilterConfig
from fusion.modes import register_configured_mode
from fusion.subsystem import GHOST_ID, gated_assignment, pairwise_distance
from mvcap.errors import ConfigError
from mvcap.geometry import Rig, midpoint_two_rays
from mvcap.messages import Feedback, FusedFrame, LocalTracks, MarkerClass, TrackState

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

RIGHT, NEW = int(TrackState.RIGHT), int(TrackState.NEW)
# The classes as plain numpy scalars: comparing an array with an IntEnum member costs several times more.
_SUBSYSTEM, _TEMPORARY_PAIR, _PREDICTED, _NEW_CLASS = (
    np.int8(c)
    for c in (MarkerClass.SUBSYSTEM, MarkerClass.TEMPORARY_PAIR, MarkerClass.PREDICTED, MarkerClass.NEW)
)
_CLASS_KEYS = tuple((str(int(c)), int(c)) for c in MarkerClass)
_N_CLASSES = max(MarkerClass) + 1


@dataclass(frozen=True)
class PaperConfig:
    """Gates and filter constants of the paper mode (mm, frames, s)."""

    eps1_mm: float = 30.0  # Step 5 gate to fused markers (the paper: 30 mm)
    eps2_k: float = 3.0  # Step 6: ε2 = r_marker + k·|Δp̂|
    eps2_max_mm: float = 150.0  # bound on ε2 for a new track not yet confirmed
    reid_max_mm: float = 1000.0  # bound on ε2 for a confirmed new track (a long-lost marker coming back)
    alpha: float = 0.6
    beta: float = 0.3
    predict_acceleration: bool = True
    coast_v_tau_s: float = 0.1  # while predicted, v̂ decays with this time constant (damped Eq. 2)
    coast_a_tau_s: float = 0.02  # and â with this one
    max_predict_s: float = 0.1  # a marker predicted longer is output as a gap; its ID stays reserved
    min_support: int = 2
    confirm_frames: int = 5
    ambiguity_mm: float = 20.0  # Step 6 waits while the second-nearest candidate is within this margin
    wait_frames: int = 3  # but at most this many frames
    max_pair_gap_mm: float = 12.0  # class 2: largest ray gap of a temporary pair
    min_pair_angle_deg: float = 5.0


@dataclass
class _Rows:
    """All local-track rows of one frame set, concatenated over subsystems. R rows."""

    local: Sequence[LocalTracks]
    sub: IntArray  # (R,) subsystem id
    local_id: IntArray  # (R,)
    gid: IntArray  # (R,) global id after this frame's decisions (-1 = none, GHOST_ID = invalid)
    state: NDArray[np.int8]  # (R, 2)
    p: FloatArray  # (R, 3)
    used: BoolArray  # (R,) fused into its marker this frame
    bounds: list[int]  # rows bounds[i]:bounds[i + 1] are those of local[i]
    right: BoolArray  # (R,) both cameras in the right state and a 3D position (class 1 material)

    @classmethod
    def build(cls, local: Sequence[LocalTracks]) -> _Rows:
        def cat(arrays: list[Any], tail: tuple[int, ...], dtype: Any) -> Any:
            return np.concatenate(arrays) if arrays else np.zeros((0, *tail), dtype=dtype)

        lengths = [len(t) for t in local]
        state = cat([t.state for t in local], (2,), np.int8)
        p = cat([t.p_mm for t in local], (3,), np.float64)
        return cls(
            local=local,
            sub=np.repeat(np.array([t.subsystem_id for t in local], dtype=np.int64), lengths),
            local_id=cat([t.local_id for t in local], (), np.int64),
            gid=cat([t.global_id for t in local], (), np.int64),  # a copy: concatenate never aliases
            state=state,
            p=p,
            used=np.zeros(sum(lengths), dtype=bool),
            bounds=[0, *itertools.accumulate(lengths)],
            right=(state[:, 0] == RIGHT) & (state[:, 1] == RIGHT) & np.isfinite(p[:, 0]),
        )

    @functools.cached_property
    def cams(self) -> IntArray:
        """(R, 2) rig camera indices (only Step 3 needs them)."""
        lengths = [len(t) for t in self.local]
        pairs = np.array([t.cameras for t in self.local], dtype=np.int64).reshape(-1, 2)
        return np.repeat(pairs, lengths, axis=0)

    @functools.cached_property
    def uv(self) -> FloatArray:
        """(R, 2, 2) distorted pixels (only Step 3 needs them)."""
        if not self.local:
            return np.zeros((0, 2, 2))
        return np.concatenate([t.uv_px for t in self.local])


class PaperFusion:
    """The paper's fusion centre for n = len(labels) markers."""

    name = "paper"

    def __init__(
        self,
        rig: Rig,
        labels: Sequence[str],
        rate_hz: float,
        marker_diameter_mm: float = 25.0,
        config: PaperConfig | None = None,
    ) -> None:
        if not labels:
            raise ConfigError("paper fusion needs the marker set: at least one label (n known in advance)")
        self.rig = rig
        self.labels = tuple(labels)
        self.n = len(self.labels)
        self.rate_hz = float(rate_hz)
        self.radius_mm = marker_diameter_mm / 2
        self.config = config or PaperConfig()
        c = self.config
        dt = 1.0 / self.rate_hz
        self.filter = AlphaBetaFilter(
            self.n,
            FilterConfig(
                c.alpha,
                c.beta,
                self.rate_hz,
                c.predict_acceleration,
                coast_v_decay=float(np.exp(-dt / c.coast_v_tau_s)) if c.coast_v_tau_s > 0 else 1.0,
                coast_a_decay=float(np.exp(-dt / c.coast_a_tau_s)) if c.coast_a_tau_s > 0 else 1.0,
            ),
        )
        self._max_predict = max(1, round(c.max_predict_s * self.rate_hz))
        self._centers = np.stack([cam.center_mm for cam in rig.cameras])
        self.reset()

    def reset(self) -> None:
        self.filter.reset()
        self._cleared = np.zeros(0, dtype=np.int64)
        self._new_age: dict[tuple[int, int], int] = {}
        self._stats: dict[str, Any] = {}

    def stats(self) -> dict[str, Any]:
        return dict(self._stats)

    # -- gates ------------------------------------------------------------------------------------------
    def eps2_mm(self, cap_mm: float | None = None) -> FloatArray:
        """Step 6's adaptive gate (n,): ε2 = r_marker + k·|Δp̂|, bounded by `cap_mm` (default `eps2_max_mm`).

        Δp̂ grows by Eq. (3) while a marker is only predicted, so the gate opens with the occlusion's length.
        """
        cap = self.config.eps2_max_mm if cap_mm is None else cap_mm
        dp_hat = self.filter.dp_hat
        err = np.sqrt(np.add.reduce(dp_hat * dp_hat, axis=1))  # |Δp̂|, as np.linalg.norm computes it
        eps2 = np.minimum(self.radius_mm + self.config.eps2_k * err, cap)
        # Until three measurements give a velocity and an error, the prediction is only a position.
        return np.asarray(np.where(self.filter.n_measured < 3, max(cap, self.config.eps2_max_mm), eps2))

    # -- the procedure ----------------------------------------------------------------------------------
    def fuse(
        self, local: Sequence[LocalTracks], frame_index: int, t_ns: int
    ) -> tuple[FusedFrame, list[Feedback]]:
        """Steps 1–9 for one frame set."""
        rows = _Rows.build(local)
        p_hat = self.filter.predict()  # Step 1
        eps2 = self.eps2_mm()
        acquired = self.filter.acquired
        cls = np.zeros(self.n, dtype=np.int8)
        self._space_time_constraint(rows, p_hat, eps2, acquired)
        total, count = self._step2_subsystem_tracks(rows, cls)
        cross = self._step3_temporary_pairs(rows, cls, acquired, p_hat, eps2)
        cls[acquired & (cls == 0)] = _PREDICTED  # Step 4 (may still be claimed in Step 6)
        um = self._new_rows(rows)
        self._step5_associate_fused(rows, um, total, count)
        self._step6_identify(rows, um, cls, cross, p_hat, total, count)
        fused, measured = self._step7_mean(cls, total, count, cross)
        self.filter.update(fused, measured, self._common_velocity(cls))  # Step 8
        frame = self._frame(frame_index, cls, count, t_ns)
        feedback = self._step9_feedback(rows, local, frame_index)
        return frame, feedback

    def _space_time_constraint(
        self, rows: _Rows, p_hat: FloatArray, eps2: FloatArray, acquired: BoolArray
    ) -> None:
        """§III.B.1: a subsystem track far from its marker's prediction loses the ID (it becomes new)."""
        has = (rows.gid >= 0) & (rows.gid < self.n)
        rows.gid[(rows.gid >= self.n) | (rows.gid == GHOST_ID)] = -1
        idx = (has & np.isfinite(rows.p[:, 0])).nonzero()[0]
        g = rows.gid.take(idx)
        diff = rows.p.take(idx, axis=0) - p_hat.take(g, axis=0)
        d = np.sqrt(np.add.reduce(diff * diff, axis=1))  # NaN where the marker has no prediction: kept
        far = (d > np.maximum(eps2.take(g), self.config.eps1_mm)) & acquired.take(g)
        cleared = idx[far]
        rows.gid[cleared] = -1
        self._cleared = cleared  # may join a marker in Steps 5–6 but not take a free ID
        _one_row_per_id(rows, p_hat)
        self._one_marker_one_id(rows, p_hat)

    def _one_marker_one_id(self, rows: _Rows, p_hat: FloatArray) -> None:
        """Space-time constraint between subsystems: tracks of two IDs at one place (within ε1) are one marker.

        The ID whose prediction is nearer keeps it; the other ID's tracks there lose it (they become new and
        join the winner in Step 5). Without this, a subsystem that took a wrong ID keeps a duplicate alive.
        """
        good = ((rows.gid >= 0) & rows.right).nonzero()[0]
        if good.size < 2:
            return
        which = rows.gid.take(good)  # IDs are < n here (the space-time constraint cleared the others)
        count = np.bincount(which, minlength=self.n)
        ids = count.nonzero()[0]  # ascending, as np.unique
        if ids.size < 2:
            return
        mean = _sums_by_id(which, rows.p.take(good, axis=0), self.n)[ids] / count.take(ids)[:, None]
        close = pairwise_distance(mean, mean) < self.config.eps1_mm
        if np.count_nonzero(close) == ids.size:  # each ID near itself only
            return
        for a, b in zip(*np.nonzero(np.triu(close, k=1)), strict=True):
            ja, jb = int(ids[a]), int(ids[b])
            err = np.linalg.norm(p_hat[[ja, jb]] - mean[a], axis=1)
            loser = jb if np.nan_to_num(err[0], nan=np.inf) <= np.nan_to_num(err[1], nan=np.inf) else ja
            rows.gid[good[rows.gid[good] == loser]] = -1

    def _step2_subsystem_tracks(self, rows: _Rows, cls: NDArray[np.int8]) -> tuple[FloatArray, IntArray]:
        """Step 2 (class 1): markers with a subsystem track in the right state in both cameras."""
        good = (rows.gid >= 0) & rows.right
        rows.used |= good
        sel = good.nonzero()[0]
        gid = rows.gid.take(sel)
        total = _sums_by_id(gid, rows.p.take(sel, axis=0), self.n)
        count = np.bincount(gid, minlength=self.n)
        cls[count > 0] = _SUBSYSTEM
        return total, count

    def _step3_temporary_pairs(
        self, rows: _Rows, cls: NDArray[np.int8], acquired: BoolArray, p_hat: FloatArray, eps2: FloatArray
    ) -> FloatArray:
        """Step 3 (class 2): two cameras in the right state, in no common subsystem, joined by the cross line."""
        cross = np.full((self.n, 3), np.nan)
        todo = acquired & (cls == 0)
        if not np.count_nonzero(todo):
            return cross
        ids = rows.gid
        # Only markers with two or more camera sides in the right state can have two cameras: count them first.
        named = ids >= 0
        sides = (rows.state == RIGHT) & (named & todo.take(np.where(named, ids, 0)))[:, None]  # (R, 2)
        if np.count_nonzero(sides) < 2:
            return cross
        n_sides = np.bincount(ids.repeat(2)[sides.ravel()], minlength=self.n)
        for j in (todo & (n_sides >= 2)).nonzero()[0]:
            sel = (ids == j).nonzero()[0]
            obs = [
                (int(rows.cams[r, s]), rows.uv[r, s])
                for r in sel
                for s in (0, 1)
                if rows.state[r, s] == RIGHT
            ]
            by_cam = dict(obs)
            if len(by_cam) < 2:
                continue
            point = self._best_cross_line(by_cam, p_hat[j])
            if point is not None and np.linalg.norm(point - p_hat[j]) <= max(eps2[j], self.config.eps1_mm):
                cross[j] = point
                cls[j] = _TEMPORARY_PAIR
        return cross

    def _best_cross_line(self, by_cam: dict[int, FloatArray], p_hat: FloatArray) -> FloatArray | None:
        """The cross line of the camera pair with the smallest ray gap (wide enough angle). None if none fits."""
        cams = self.rig.cameras
        rays = {c: cams[c].rays(uv.reshape(1, 2))[1][0] for c, uv in by_cam.items()}
        best, best_gap = None, self.config.max_pair_gap_mm
        min_cos = np.cos(np.radians(self.config.min_pair_angle_deg))
        for a, b in itertools.combinations(sorted(by_cam), 2):
            if abs(float(rays[a] @ rays[b])) > min_cos:
                continue
            pt, gap, _, _ = midpoint_two_rays(
                self._centers[a], rays[a][None], self._centers[b], rays[b][None]
            )
            if np.isfinite(gap[0]) and gap[0] <= best_gap:
                best, best_gap = pt[0], float(gap[0])
        return best

    def _new_rows(self, rows: _Rows) -> IntArray:
        """The new local tracks UM_i: no global ID, a 3D position, both cameras right or new."""
        ok = np.logical_and.reduce((rows.state == RIGHT) | (rows.state == NEW), axis=1)
        new: IntArray = ((rows.gid < 0) & ok & np.isfinite(rows.p[:, 0])).nonzero()[0]
        return new

    def _associate(
        self, rows: _Rows, um: IntArray, targets: IntArray, ref: FloatArray, gate: FloatArray
    ) -> tuple[IntArray, IntArray]:
        """Nearest neighbour within `gate` (per target), one-to-one inside each subsystem (a subsystem cannot
        see one marker twice) and never onto a marker the subsystem already holds. → (row, marker) pairs."""
        free = um[rows.gid[um] < 0]
        none = np.zeros(0, dtype=np.int64)
        if free.size == 0 or targets.size == 0:
            return none, none
        d_all = pairwise_distance(rows.p[free], ref[targets])  # (F, T)
        near = d_all <= gate[targets][None, :]
        if not np.count_nonzero(near):  # no new track near any target: nothing to decide
            return none, none
        out_r: list[IntArray] = [none]
        out_t: list[IntArray] = [none]
        subs = rows.sub[free]
        for sub in np.unique(subs[np.logical_or.reduce(near, axis=1)]):  # the others would assign nothing
            in_sub = subs == sub
            r_idx = free[in_sub]
            held = rows.gid[(rows.sub == sub) & (rows.gid >= 0)]
            is_held = np.logical_or.reduce(targets[:, None] == held[None, :], axis=1)
            d = np.where(is_held[None, :] | ~near[in_sub], np.inf, d_all[in_sub])
            r, c = gated_assignment(d, float(np.max(gate[targets])))
            out_r.append(r_idx[r])
            out_t.append(targets[c])
        return np.concatenate(out_r), np.concatenate(out_t)

    def _step5_associate_fused(self, rows: _Rows, um: IntArray, total: FloatArray, count: IntArray) -> None:
        """Step 5, Eq. (9): a new track joins a fused marker when within ε1 of the mean of its local tracks."""
        if um.size == 0:
            return
        targets = (count > 0).nonzero()[0]
        mean = np.divide(total, np.maximum(count, 1)[:, None])
        gate = np.full(self.n, self.config.eps1_mm)
        r, t = self._associate(rows, um, targets, mean, gate)
        if r.size == 0:
            return
        rows.gid[r] = t
        rows.used[r] = True
        np.add.at(total, t, rows.p[r])
        np.add.at(count, t, 1)

    def _step6_identify(
        self,
        rows: _Rows,
        um: IntArray,
        cls: NDArray[np.int8],
        cross: FloatArray,
        p_hat: FloatArray,
        total: FloatArray,
        count: IntArray,
    ) -> None:
        """Step 6, Eqs. (8) and (10): the new tracks no fused marker took are identified among the unresolved
        markers (class 2 or 3, IDs kept reserved however long they are lost) or take a never-used ID.

        Choices the paper leaves open: the new tracks of all subsystems are first grouped (one per subsystem,
        within ε1) so that one physical marker is decided once; the groups are matched one-to-one to the
        unresolved markers by increasing distance (Hungarian, i.e. mutual nearest neighbours, not the order the
        tracks come in); a group whose nearest and second-nearest candidates are within `ambiguity_mm` of each
        other waits up to `wait_frames`; a group not yet confirmed (fewer than `min_support` subsystems and
        younger than `confirm_frames`) may take an unresolved marker within ε2 ≤ `eps2_max_mm` only, a confirmed
        one within ε2 ≤ `reid_max_mm` (the Eq. 3 error of a long-lost marker). What is left takes a never-used
        ID when confirmed; once every ID has a state, a group no unresolved marker is near is an invalid marker.
        """
        left = um[rows.gid[um] < 0]
        if left.size == 0:
            self._new_age = {}  # no new track waits
            return
        subs, lids = rows.sub.tolist(), rows.local_id.tolist()
        keys = [(subs[r], lids[r]) for r in left.tolist()]
        self._new_age = {k: self._new_age.get(k, 0) + 1 for k in keys}
        measured = (count > 0).nonzero()[0]
        dup = np.zeros(left.size, dtype=bool)
        if measured.size:
            mean = total[measured] / count[measured, None]
            dup = pairwise_distance(rows.p[left], mean).min(axis=1) < self.config.eps1_mm
        cand = left[~dup]
        groups = _clusters(rows.p[cand], rows.sub[cand], self.config.eps1_mm)
        members = [cand[g] for g in groups]
        member_rows = [m.tolist() for m in members]
        age_list = [max(self._new_age[(subs[r], lids[r])] for r in m) for m in member_rows]
        confirmed = np.array(
            [
                len({subs[r] for r in m}) >= self.config.min_support or age >= self.config.confirm_frames
                for m, age in zip(member_rows, age_list, strict=True)
            ],
            dtype=bool,
        )
        ages = np.array(age_list)
        cleared_set = set(self._cleared.tolist())
        cleared = np.array([not cleared_set.isdisjoint(m) for m in member_rows], dtype=bool)
        centres = _group_means(rows.p, members)
        targets = ((cls == _TEMPORARY_PAIR) | (cls == _PREDICTED)).nonzero()[0]
        ref = np.where(np.isfinite(cross), cross, p_hat)[targets]
        dist = pairwise_distance(centres, ref)
        far = self.eps2_mm(self.config.reid_max_mm)[targets][None]
        gate = np.where(confirmed[:, None], far, self.eps2_mm()[targets][None])
        d = np.where(dist <= gate, dist, np.inf)
        gi, ti = gated_assignment(d, float(np.max(gate, initial=0.0)))
        taken = np.zeros(len(members), dtype=bool)
        for g, t in zip(gi, ti, strict=True):
            if ages[g] < self.config.wait_frames and self._ambiguous(d, g, t):
                taken[g] = True  # wait: not a ghost, not identified yet
                continue
            self._claim(rows, members[g], int(targets[t]), cls, total, count)
            cross[targets[t]] = np.nan
            taken[g] = True
        never = (~self.filter.acquired & (cls == 0)).nonzero()[0]
        for g in (~taken & confirmed & ~cleared).nonzero()[0]:
            if never.size == 0:
                break
            self._claim(rows, members[g], int(never[0]), cls, total, count)
            never = never[1:]
            taken[g] = True
        if never.size == 0:
            near_any = (dist <= far).any(axis=1)
            for g in (~taken & ~near_any).nonzero()[0]:
                rows.gid[members[g]] = GHOST_ID
            rows.gid[left[dup]] = GHOST_ID

    def _ambiguous(self, d: FloatArray, g: int, t: int) -> bool:
        """True when group g's second-nearest marker, or marker t's second-nearest group, is within the margin."""
        row = np.delete(d[g], t)
        col = np.delete(d[:, t], g)
        second = min(np.min(row, initial=np.inf), np.min(col, initial=np.inf))
        return bool(second - d[g, t] < self.config.ambiguity_mm)

    def _claim(
        self,
        rows: _Rows,
        members: IntArray,
        j: int,
        cls: NDArray[np.int8],
        total: FloatArray,
        count: IntArray,
    ) -> None:
        """Give marker j the new tracks `members` (class 4: fused with them this frame)."""
        rows.gid[members] = j
        rows.used[members] = True
        np.add.at(total, np.full(members.size, j), rows.p[members])
        count[j] += members.size
        cls[j] = _NEW_CLASS

    def _step7_mean(
        self, cls: NDArray[np.int8], total: FloatArray, count: IntArray, cross: FloatArray
    ) -> tuple[FloatArray, BoolArray]:
        """Step 7, Eq. (11): uniform mean of the local tracks of each marker; class 2 takes its cross line."""
        has = count > 0
        with_count = np.where(has, count, 1)[:, None]
        pair = cls == _TEMPORARY_PAIR
        fused = np.where(pair[:, None], cross, np.where(has[:, None], total / with_count, np.nan))
        return fused, has | pair

    def _common_velocity(self, cls: NDArray[np.int8]) -> FloatArray | None:
        """The markers' shared motion (3,) mm/s: median v̂ of the class-1 markers with a velocity, or None.

        A choice beyond the paper's Eq. (2) for class 3: the n markers are on one performer, so a hidden marker
        coasts towards the velocity of the body rather than extrapolating its own swing.
        """
        ok = (cls == _SUBSYSTEM) & (self.filter.n_measured >= 3)
        if np.count_nonzero(ok) < 3:
            return None
        v = np.sort(self.filter.v_hat[ok], axis=0)  # np.median's result, without its overhead
        if np.isnan(v).any():
            return np.asarray(np.median(v, axis=0), dtype=np.float64)
        half = len(v) // 2
        return np.asarray(v[half] if len(v) % 2 else (v[half - 1] + v[half]) / 2.0, dtype=np.float64)

    def _frame(self, frame_index: int, cls: NDArray[np.int8], count: IntArray, t_ns: int) -> FusedFrame:
        f = self.filter
        acquired = f.acquired
        lost = acquired & (f.frames_since > self._max_predict)  # output gap; the ID stays reserved
        n_class = np.bincount(cls, minlength=_N_CLASSES).tolist()
        self._stats = {
            "frame_index": frame_index,
            "classes": {key: n_class[c] for key, c in _CLASS_KEYS},
            "acquired": int(np.count_nonzero(acquired)),
            "lost": int(np.count_nonzero(lost)),
        }
        acq = acquired[:, None]
        return FusedFrame(
            frame_index=frame_index,
            ids=np.arange(self.n, dtype=np.int64),
            labels=self.labels,
            p_mm=np.where(lost[:, None], np.nan, f.p),
            v_mm_s=np.where(acq, f.v_hat, np.nan),
            a_mm_s2=np.where(acq, f.a_hat, np.nan),
            err_p_mm=np.where(acq, f.dp, np.nan),
            marker_class=cls.copy(),
            n_sources=np.where(cls == _TEMPORARY_PAIR, 2, count).astype(np.int16),
            timestamps_ns={"fused": t_ns},
        )

    def _step9_feedback(self, rows: _Rows, local: Sequence[LocalTracks], frame_index: int) -> list[Feedback]:
        """Step 9: feed the global IDs and fused positions back to every subsystem (classes 4 and 5 are the
        ones that change anything there: new tracks get their ID, occluded tracks the position to carry on).
        Tracks that lost their ID get -1, invalid ones `GHOST_ID`."""
        _one_row_per_id(rows, self.filter.p)
        gid_all = rows.gid
        named = gid_all >= 0
        # Fused (or predicted) position of every row's marker, NaN for rows without an ID.
        pos_all = np.where(named[:, None], self.filter.p.take(np.where(named, gid_all, 0), axis=0), np.nan)
        ids = [t.subsystem_id for t in local]
        blocks = len(set(ids)) == len(ids)  # the usual case: each subsystem's rows are one block
        out = []
        for i, t in enumerate(local):
            if blocks:
                sel: slice | BoolArray = slice(rows.bounds[i], rows.bounds[i + 1])
            else:
                sel = rows.sub == t.subsystem_id
            out.append(
                Feedback(
                    t.subsystem_id, frame_index, rows.local_id[sel].copy(), gid_all[sel].copy(), pos_all[sel]
                )
            )
        self._stats["ghost_tracks"] = int(np.count_nonzero(gid_all == GHOST_ID))
        self._stats["local_rows"] = int(gid_all.size)
        self._stats["used_rows"] = int(np.count_nonzero(rows.used))
        return out


def _one_row_per_id(rows: _Rows, ref_mm: FloatArray) -> None:
    """A subsystem holds each global ID on one local track only (§III.B.1: one marker, one track).

    When a marker comes back as a new track and Step 6 gives it the ID, the track that carried the ID through the
    occlusion (class 5) still holds it; a subsystem's wrong match can also leave two tracks with one ID. The
    track nearest `ref_mm` (the prediction, or in Step 9 the fused position) keeps the ID; a track with no 3D
    position loses to one with a position; between two without, the older one (smaller local ID) keeps it.
    The others lose the ID and are new again, so two points are never averaged into one marker.
    """
    idx = (rows.gid >= 0).nonzero()[0]
    if idx.size < 2:
        return
    g = rows.gid.take(idx)
    key = rows.sub.take(idx) * (int(g.max()) + 1) + g
    order = np.argsort(key, kind="stable")
    k = key.take(order)
    dup = k[1:] == k[:-1]
    if not dup.any():
        return
    for start in np.unique(np.flatnonzero(dup)):
        if start > 0 and k[start - 1] == k[start]:
            continue  # inside a run already handled
        stop = start + 1
        while stop < k.size and k[stop] == k[start]:
            stop += 1
        run = idx.take(order[start:stop])
        gid = int(rows.gid[run[0]])
        d = np.linalg.norm(rows.p.take(run, axis=0) - ref_mm[gid], axis=1) if gid < ref_mm.shape[0] else None
        if d is None or not np.isfinite(d).any():
            keep = run[np.argmin(rows.local_id.take(run))]
        else:
            keep = run[np.nanargmin(d)]
        rows.gid[run[run != keep]] = -1


def _sums_by_id(ids: IntArray, p: FloatArray, n: int) -> FloatArray:
    """Sums (n, 3) of the points `p` (K, 3) per ID `ids` (K,) in 0..n-1, added in row order (as `np.add.at`)."""
    total = np.empty((n, 3))
    for k in range(3):
        total[:, k] = np.bincount(ids, weights=p[:, k], minlength=n)
    return total


def _group_means(p: FloatArray, groups: Sequence[IntArray]) -> FloatArray:
    """Mean (G, 3) of the points `p` of each group of row indices; the sums run in row order, as `mean` does."""
    if not groups:
        return np.zeros((0, 3))
    which = np.repeat(np.arange(len(groups)), [len(g) for g in groups])
    total = np.zeros((len(groups), 3))
    np.add.at(total, which, p[np.concatenate(groups)])
    return np.asarray(total / np.bincount(which, minlength=len(groups))[:, None], dtype=np.float64)


def _clusters(p: FloatArray, sub: IntArray, radius_mm: float) -> list[IntArray]:
    """Group points (K, 3) closer than `radius_mm` (single link), at most one per subsystem `sub` (K,)."""
    k = len(p)
    if k == 0:
        return []
    d = pairwise_distance(p, p)
    label = np.full(k, -1)
    out: list[IntArray] = []
    subs = sub.tolist()
    for i in np.argsort(-(d < radius_mm).sum(axis=1)).tolist():
        if label[i] >= 0:
            continue
        first: dict[int, int] = {}  # subsystem → its first point near i, as np.unique(return_index) picks
        for j in ((d[i] < radius_mm) & (label < 0)).nonzero()[0].tolist():
            first.setdefault(subs[j], j)
        members = np.array([first[s] for s in sorted(first)], dtype=np.int64)
        label[members] = len(out)
        out.append(members)
    return out


register_configured_mode("paper", PaperFusion, PaperConfig)
