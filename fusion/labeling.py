"""Automatic labelling of fused tracks with a marker set, live and offline, and its scoring against truth.

Owns `Labeller`, a post-fusion stage: it reads each `FusedFrame` (rows `ids`, `p_mm`, `marker_class`; the row
count may vary), gives each track ID a label from the `MarkerSet` or none, keeps the label while that ID lives,
and writes the labels on the frame's `labels` (unlabelled rows keep the tracker's own name, e.g. `ID12`). Also
`score_labels`, the share of fused samples correctly, wrongly and not labelled against labelled truth.

Method, per frame set (measured rows only; predicted rows keep their ID's label but are no evidence):
1. Check: every labelled track is tested against its labelled rigid partners (pairs whose learned distance SD is
   below `rigid_sd_mm`); a track that breaks more of them than it keeps for `strikes` frames loses its label;
   two labelled tracks that fit far better swapped (the tracker exchanged their IDs) exchange labels (`_swap`);
   a segment whose labels permuted keep its shape (a flat head or pelvis, left and right exchanged: its mirror
   image turned over) is relabelled so when its stable pairs to other segments fit far better (`_turn`). Such a
   segment placed whole (seeded) is held but not given out until those pairs fit it `turn_confirm` better as
   labelled than turned: with nothing to tell it from its mirror image, its labels would be a guess.
2. Grow: each free label (held by no track seen now) × each unlabelled track is scored by its distances to the
   labelled tracks over the rigid pairs; a pair is taken when it agrees with 2 or more partners, breaks none, and
   is the only plausible track for the label and the only plausible label for the track (the margin test), or,
   for a label of no segment or of one already started, when every rival at the looser gate breaks the gate
   and costs 1.5× + 2 more (`_dominant`), or when two labels × two tracks meet no other and one pairing fits,
   the crossed one not or at 1.5× + 2 more (`_closed_pairs`: a wrist's two markers on a bent hand); a dominant
   label needs `dominant_pairs` pairs. With half the set's markers given out, the last free labels are assigned
   together (`_complete`, Hungarian on the same costs): each pair of the best assignment is taken when, that
   pair forbidden, the next best costs `margin` × + 2 more over the pairs that change (a torso twisted away from
   its learned shape, its markers each plausible on two tracks).
3. Seed: a segment none of whose markers is labelled is searched whole: track triples matching its widest
   triangle up to scale (0.8–1.25), a proper similarity fit of its template predicting the rest, hypotheses
   costed by fit residual, markers missing and (planar or 3-marker segments, while the subject stands as in
   the take learned) the world's up; the best is taken only when no other hypothesis comes within `margin`
   (rivals counted more widely than winners: `_unique_winner`). A 4-marker segment may be seeded from 3,
   searched from each of its 4 triangles (so a placement turned by one marker meets the right one as a rival)
   and taken only when its labelled neighbours confirm it, and when the same tracks turned onto another of its
   triangles (unconfirmed) do not fit as well. A 5+ marker segment whose widest triangle is not seen is searched
   from the widest triangle without each of its markers (a placement so found needs 3 stable pairs to labelled
   neighbours). A 2-marker segment is seeded from its labelled neighbours as a pair of tracks (`_seed_pair`;
   tied with the same two tracks crossed, by a proper fit with 2 labelled partners rigid to both, `_chiral_pair`),
   and so are two markers of a larger segment that no triangle places (`_seed_sub_pair`: a foot's heel and
   ankle, its toes hidden), when every pair of its markers that fits agrees and the two tracks fit no other
   pair of its markers nearly as well. Each segment seeded, the neighbourhoods it completes predict their
   markers and the search runs again, in the same frame. A subject with no segment labelled and none deciding
   alone (its first frame in view) is searched body-wide (`_seed_joint`): two segments' placements together, one
   of them whole, 7 markers or more, at one scale, confirmed by 4 stable pairs between them, none broken, their
   residuals within a half tolerance; the least-cost pair is taken when no other confirmed pair disagrees
   within the margin. A first labelling that stays short of the tracks seen (a pose far from the learned one:
   a shank placed on an arm blocks the arm and the torso) meets rivals, the same labeller started afresh some
   frames later, and the rival's labels replace it when they hold together better (`_rivals`).
Given out: a group (a segment, or a marker of none) is given out once tied to the body: 4 or more of its markers
labelled together, or stable pairs to tied groups kept well within their gates and few broken (`_hidden`). A
triangle placed on another limb, or a marker grown from a mirrored head, waits (held, anchoring) until it is.
Scale: each segment's scale is estimated from its labelled tracks (a new subject of other proportions), others
use the median of those known; a segment pair's tolerance grows with its scale over 1. A label once given sticks
to its ID; a label whose track has gone is free for a new ID that fits it (re-labelling from the neighbours after
an ID change). Never a guess: when two hypotheses fit alike, the markers stay unlabelled.
The check's pair counts and the swap's costs run compiled once `mvcap.kernels` is loaded (`label_check`,
`pair_costs`; the NumPy code here is their reference, the same labels to the bit). The usual frame set (every
track labelled, or every label held) costs the check alone; a segment's placements are fitted in one batched
similarity fit (`_fit_placements`).
NOT here: the tracker and its IDs (`fusion.nview`), the marker set and its file (`fusion.markerset`).
"""

from __future__ import annotations

import copy
import itertools
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol, cast

import numpy as np
from numpy.typing import NDArray

from fusion import assignment
from fusion.assignment import linear_sum_assignment
from fusion.markerset import MarkerSet
from mvcap import kernels
from mvcap.geometry import kabsch, proper_rotation
from mvcap.messages import Blobs2D, FusedFrame, LocalTracks, MarkerClass

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
_UP = {"x": 0, "y": 1, "z": 2}
_PREDICTED = int(MarkerClass.PREDICTED)  # compared as an int: numpy compares an IntEnum with an array slowly
_SOFT_BAD = 3  # a whole segment is suspect when it breaks this many stable pairs across (and most of them)
_COMPILED_MAX_MARKERS = (
    130  # the compiled swap costs sum as NumPy does up to 128 terms (`_numba_post._sum_row`)
)
_COMPILED_MAX_TERMS = 128  # ... and so do the compiled turn costs


@dataclass(frozen=True)
class LabellingConfig:
    """Tolerances of the labeller (mm unless named otherwise)."""

    rigid_sd_mm: float = 10.0  # a pair whose learned distance SD is below this is a rigid pair
    tol_mm: float = 10.0  # distance tolerance of a rigid pair: tol_mm + tol_sd·SD + tol_rel·distance
    tol_sd: float = 3.0
    tol_rel: float = 0.05
    tol_scales: bool = True  # the SD and relative parts of a tolerance grow with a segment's scale over 1
    soft_rel: float = 0.05  # further relative tolerance of pairs across segments
    soft_max_mm: float = 600.0  # pairs across segments further apart than this are no evidence
    unknown_scale_rel: float = 0.2  # extra relative tolerance while no segment scale is known
    scale_min: float = 0.8
    scale_max: float = 1.25
    fit_rms_mm: float = 12.0  # a segment hypothesis fits its tracks within this RMS (at scale 1)
    seed_tol_mm: float = 16.0  # a track triangle matches a segment's when each side is within this
    margin: float = 1.5  # a hypothesis wins when the runner-up costs this much more
    up_spread_deg: float = 25.0  # segments whose up varied less than this in the take learned use the up
    up_deg: float = 30.0  # cost unit of the up's angle
    strikes: int = 3  # frames of broken rigid pairs before a label is taken off its track
    seed_every: int = 3  # frames between whole-segment searches while segments are missing
    seed_eager: bool = True  # search every frame while under half the tracks seen are labelled
    seed_pairs: bool = True  # label 2-marker segments from their neighbours as pairs of tracks
    pair_anchors: int = 3  # ... each of the two with this many stable pairs to labelled tracks
    pair_chirality: bool = True  # ... and tied with the same tracks crossed, told apart by a proper fit
    seed_sub_pairs: bool = True  # ... and 2 markers of a larger segment that no triangle places
    sub_pair_anchors: int = (
        1  # ... each marker of that segment with this many stable pairs to labelled tracks
    )
    grow_pairs: bool = True  # grow takes two labels × two tracks that fit only as one of their two pairings
    grow_dominant: bool = True  # ... and a label × track whose every rival fits far worse (`_dominant`),
    dominant_mean: float = 0.1  # ... its mean min(z, 3)² over its pairs at most this
    dominant_pairs: int = 4  # ... over this many pairs or more (3: a shoulder grown onto the head)
    seed_joint: bool = True  # no segment labelled: two placed together (`_seed_joint`), ...
    joint_short: int = 2  # ... each up to this many markers short, one of the two whole,
    joint_confirm: int = 4  # ... confirmed by this many stable pairs between them, none broken,
    joint_residual: float = 0.25  # ... their mean min(z, 3)² at most this (z: residual / tolerance),
    joint_markers: int = 7  # ... placing this many markers between them, their scales within 10 %
    # A segment seeded alone with nothing labelled, still alone `challenge_frames` later, is searched body-wide
    # again over every track, its own too (`_challenge`): a joint placement that disagrees with it replaces it
    challenge_lone: bool = True
    challenge_frames: int = 3
    challenge_window: int = 120  # ... for at most this many frames after it was seeded
    # Nothing labelled and the usual search labels no body: every other way to start (each segment that wins
    # alone, the two-segment placement) is grown in a sandbox, the one that holds together best kept (`_body_start`)
    body_start: bool = True
    body_start_share: float = (
        0.5  # ... when the usual search labels fewer of the set's markers, or breaks a pair
    )
    body_reject_broken: int = 3  # ... and none kept when the best breaks this many stable pairs (0 = off)
    flat_needs_up: bool = False  # a flat segment is seeded alone only standing as it stood (its mirror image)
    rival_rms: float = 1.5  # a segment fit up to this × `fit_rms_mm` is a rival (never a winner past 1×)
    rival_short: bool = True  # a segment fit one marker short is a rival on other tracks (a twin)
    seed_three_of_four: bool = True  # a 4-marker segment may be seeded from 3 (every triangle its base)
    seed_any_missing: bool = True  # a 5+ marker segment is searched whichever one of its markers is hidden,
    base_area_rel: float = 0.4  # ... from its triangles spanning this share of its widest one's area or more,
    extra_confirm: int = 3  # ... found without its widest's markers, confirmed by this many stable pairs
    seed_confirm: int = 1  # a segment is labelled when the same tracks win this many searches in a row
    seed_predict: bool = True  # a segment seeded, the neighbourhoods it completes predict in the same frame
    seed_passes: int = 3  # whole-segment searches per frame while each one labels a segment
    seed_max_cost: float = (
        4.0  # a whole-segment hypothesis costing more than this is no hypothesis, even alone
    )
    seed_soft_ratio: float = 3.0  # ... nor one breaking more than 1 in this many of its stable pairs kept
    # A placed segment's predicted marker takes no track when a second lies within this share of the prediction's
    # gate further than the nearest (`_predict`)
    predict_ambiguous: float = 0.5
    lever_rel: float = 0.1  # a neighbourhood's prediction gate grows by this share of its distance to them
    swap_ratio: float = 0.7  # two labelled tracks swap labels when swapped they cost under this share of now
    swap_gain: float = 8.0  # ... and this much less (capped squared residuals, in tolerances: 2 pairs broken)
    # Every `swap_loose_period` frames, a segment with a pair off by over this share of its gate (none broken) is
    # fitted with each two of its markers exchanged (0 = off) ...
    swap_loose: float = 0.7
    swap_loose_ratio: float = (
        0.5  # ... and the best exchange made when its fit RMS is under this share of now
    )
    swap_loose_every: int = 60  # ... tried again on the same tracks only this many frames later
    swap_loose_period: int = 10  # frames between these checks
    turn_segments: bool = True  # a segment labelled as its mirror image (a flat head turned over) is turned
    turn_tol_mm: float = 10.0  # ... its near-symmetries keep every distance inside it within this
    # ... and such a segment placed whole (seeded) is not published until its stable pairs to other segments
    # fit this much better (capped squared residuals, in tolerances) as labelled than as each symmetry (`_turn`)
    turn_confirm: float = 4.0
    # While the labels have covered under `rival_complete` of the tracks seen for `rival_every` frames, in the
    # first `rival_window` frames after labelling began, a fresh labeller (a rival) runs beside this one; its
    # labels replace these when over its last `rival_recent` frames it held `rival_gain` more per frame
    # (labelled tracks − 2 per segment pair broken) and labels as many now; after `rival_trial` frames without
    # that the next rival starts (`_rivals`)
    rival_restart: bool = True
    rival_complete: float = 0.9
    rival_every: int = 10
    rival_trial: int = 30
    rival_gain: float = 3.0
    rival_recent: int = 5
    rival_window: int = 600
    # With half the set's markers given out, the last free labels are assigned jointly by their stable pairs
    # (`_complete`), a label staying free at this cost per pair (a pair 1.4 tolerances off)
    complete: bool = True
    complete_skip: float = 2.0
    # A group's labels are given out once it is tied to the body (`_hidden`): this many of its markers labelled
    # together, or this many stable pairs kept to tied groups (1 for a segment labelled whole; 0 = every label
    # at once) and at most one broken in this many kept
    tie_root: int = 4
    tie_pairs: int = 3
    tie_ratio: float = 1.5
    tie_gate: float = 0.5  # ... a pair kept within this share of its gate (the check's 1.5 tolerances)


class Labeller:
    """Labels the tracks of successive fused frames with `markerset` (see the module docstring)."""

    def __init__(self, markerset: MarkerSet, config: LabellingConfig | None = None) -> None:
        self.markerset = markerset
        self.config = config or LabellingConfig()
        ms, c = markerset, self.config
        if c.complete:
            assignment.load()  # `_complete`'s solver, imported now rather than at a frame set
        m = len(ms.markers)
        self.names = ms.markers
        self.seg_of = np.full(m, -1, dtype=np.int64)
        for s, seg in enumerate(ms.segments):
            for name in seg.markers:
                self.seg_of[ms.index(name)] = s
        # each marker's group: its segment, or its own (`len(segments) + m`) when in none (`_hidden`)
        self._group = np.where(self.seg_of >= 0, self.seg_of, len(ms.segments) + np.arange(m))
        self._n_groups = len(ms.segments) + m
        self._group_size = np.bincount(self._group, minlength=self._n_groups)
        d, sd = ms.distance_mm, ms.spread_mm
        self.d_mm = np.where(np.isfinite(d), d, 0.0)
        self.sd_mm = np.where(np.isfinite(sd), sd, np.inf)
        self.rigid = np.isfinite(sd) & (sd < c.rigid_sd_mm) & np.isfinite(d)
        np.fill_diagonal(self.rigid, False)
        same = (self.seg_of[:, None] == self.seg_of[None, :]) & (self.seg_of[:, None] >= 0)
        self.hard = self.rigid & same  # pairs inside one segment: rigid by construction
        # Stable pairs across segments, near each other (across one joint): evidence, not law.
        self.soft = self.rigid & ~same & (self.d_mm < c.soft_max_mm)
        edges = np.argwhere(np.triu(self.hard | self.soft, 1))
        self._edge_a, self._edge_b = edges[:, 0].astype(np.int64), edges[:, 1].astype(np.int64)
        self._edge_hard = self.hard[self._edge_a, self._edge_b]
        # the pairs a segment's scale is read on (`_update_scales`)
        scaled = np.argwhere(np.triu(self.hard & (self.d_mm > 30.0), 1))
        self._scale_a, self._scale_b = scaled[:, 0].astype(np.int64), scaled[:, 1].astype(np.int64)
        # the markers a track breaking a segment pair is tried as (`_swap`)
        self._swap_near = self.hard | (self.soft & (self.d_mm < 300.0))
        self.up = np.eye(3)[_UP.get(ms.up_axis, 2)]
        self._seg_idx = [np.array([ms.index(n) for n in seg.markers], dtype=np.int64) for seg in ms.segments]
        self._bases = [_widest_triangle(seg.template_mm) for seg in ms.segments]
        # A 4-marker segment seen 3 of 4 is searched from each of its triangles: the placement missing any one
        # marker is proposed, so a ring's 3 markers turned by one marker meet the right placement as a rival.
        self._seed_bases = [
            _all_triangles(4) if len(seg.markers) == 4 and c.seed_three_of_four else [base]
            for seg, base in zip(ms.segments, self._bases, strict=True)
        ]
        # A 5+ marker segment, which may miss one marker, from the widest triangle without each of its markers:
        # a torso whose widest triangle has a marker hidden is found in the first frame it is seen 5 of 6.
        if c.seed_any_missing:
            for s, seg in enumerate(ms.segments):
                if len(seg.markers) > 4:
                    self._seed_bases[s] = _widest_without_each(seg.template_mm, c.base_area_rel)
        # ... and its 4th marker, seen later, is predicted from the 3 by the segment's own (rigid) shape.
        # a flat segment (a triangle, a head's four markers), whose mirror image fits it as well turned over
        self._planar = [
            len(seg.markers) <= 3
            or float(np.linalg.svd(seg.template_mm - seg.template_mm.mean(axis=0), compute_uv=False)[2])
            < 15.0
            for seg in ms.segments
        ]
        # Each segment's near-symmetries: its markers permuted with every distance inside it kept within
        # `turn_tol_mm` (a head's four, left and right exchanged: its mirror image turned over), which only the
        # pairs across segments tell apart (`_turn`).
        self._symmetries: list[tuple[IntArray, IntArray, IntArray, NDArray[np.bool_]]] = []
        for idx in self._seg_idx:
            for perm in _symmetries(self.d_mm[np.ix_(idx, idx)], c.turn_tol_mm):
                # the markers of other segments that a stable pair ties to it, as labelled or permuted
                both = np.concatenate([idx, idx[perm]])  # (2k,)
                near = np.flatnonzero(self.soft[both].any(axis=0))
                self._symmetries.append((idx, both, near, self.soft[np.ix_(both, near)]))
        self._symmetry_seg = [int(self.seg_of[sym[0][0]]) for sym in self._symmetries]
        # the segments whose mirror image only pairs to other segments tell apart (`_turn`)
        self._mirrored_segs = {
            s
            for s, sym in zip(self._symmetry_seg, self._symmetries, strict=True)
            if sym[2].size and c.turn_confirm > 0 and c.turn_segments
        }
        self._seg_hoods: list[tuple[int, IntArray, FloatArray]] = []
        for seg, idx in zip(ms.segments, self._seg_idx, strict=True):
            if len(seg.markers) == 4 and c.seed_three_of_four:
                for j, mark in enumerate(idx.tolist()):
                    order = [j] + [i for i in range(4) if i != j]
                    self._seg_hoods.append((mark, idx[order[1:]], seg.template_mm[order]))
        self._hoods = {
            ms.index(h.marker): (np.array([ms.index(n) for n in h.partners], dtype=np.int64), h.template_mm)
            for h in ms.neighbourhoods
        }
        # the constant parts of `_refresh`'s tolerances
        self._soft_rel = np.where(self.soft, c.soft_rel, 0.0)
        self._unseen = np.full((m, 3), np.nan)
        self._sd_term = c.tol_sd * np.where(np.isfinite(self.sd_mm), self.sd_mm, 0.0)
        self._frames = 0
        self._changes = 0  # counts every label given or taken off (`_assign`, `_unlabel`)
        self._placed = False  # the last segment searched had a placement (`_seed_segment`)
        self._turn_changes = -1  # `_changes` at the last `_turn`
        self.last_ns = 0
        self.rivals_taken = 0  # rivals that replaced this labeller's labels (`_rivals`)
        self.reset()

    def reset(self) -> None:
        self.label_of: dict[int, int] = {}  # track ID -> marker index
        self.holder: dict[int, int] = {}  # marker index -> track ID
        self._strikes = np.zeros(len(self.names), dtype=np.int64)  # per marker: frames its track looked wrong
        self.seg_scale = np.full(len(self.markerset.segments), np.nan)
        self._last_key: tuple[frozenset[int], frozenset[int]] | None = None
        self._pending: dict[int, tuple[tuple[int, ...], int]] = {}  # segment -> (track IDs, wins in a row)
        # (segment, frame) of a segment seeded with nothing labelled (`_challenge`)
        self._lone: tuple[int, int] | None = None
        # segments with a near-symmetry placed whole, not yet told from their mirror image: held, not published
        self._unsure: set[int] = set()
        # segment -> (frame, its tracks) when `_swap_loose` last tried it
        self._loose_tried: dict[int, tuple[int, tuple[int, ...]]] = {}
        # the rival (`_rivals`): it, and this labeller's and its scores per frame since it started
        self._rival: tuple[Labeller, list[float], list[float]] | None = None
        self._body_since = -1  # `_frames` when labels were first held (since none were), -1: none held
        self._short_since = -1  # `_frames` since when the labels have covered too few tracks
        self._n_labelled = 0  # tracks seen in the last frame that were labelled when it came
        self._tied: set[int] = set()  # groups tied to the body (`_hidden`)
        self._tie_changes = -1  # `_changes` when every labelled group was last found tied
        self._refresh()

    # --- the stage ---------------------------------------------------------------------------------------

    def step(self, fused: FusedFrame) -> FusedFrame:
        """Label `fused` (a new frame with `labels` replaced); updates the ID → label map."""
        t0 = time.perf_counter_ns()
        ids = np.asarray(fused.ids, dtype=np.int64)
        p = np.asarray(fused.p_mm, dtype=np.float64)
        measured = cast("NDArray[np.bool_]", np.isfinite(p).all(axis=1))
        if len(fused.marker_class) == len(ids):
            measured &= fused.marker_class != _PREDICTED
        self._frames += 1
        if measured.all():  # the usual frame set: every row measured
            if ids.size:
                self._label(ids, p)
        elif measured.any():
            self._label(ids[measured], p[measured])
        if self.config.rival_restart:
            self._rivals(fused, ids, p, measured)
        old = fused.labels if len(fused.labels) == len(ids) else [f"ID{i}" for i in ids.tolist()]
        marks = self._marks_of(ids)
        hidden = self._hidden(ids, p, measured) if self.label_of else set()
        if hidden:  # segments not told from their mirror image, or not tied to the body: held, not given
            marks[(marks >= 0) & np.isin(self._group[marks], list(hidden))] = -1
        marker = self.names
        names = tuple([name if m < 0 else marker[m] for m, name in zip(marks.tolist(), old, strict=True)])
        self.last_ns = time.perf_counter_ns() - t0
        return fused.with_labels(names)

    def _hidden(self, ids: IntArray, p: FloatArray, measured: NDArray[np.bool_]) -> set[int]:
        """Groups (a segment, or `len(segments) + m` for a marker `m` of none) whose labels are held, not given
        out: a segment not yet told from its mirror image (`_unsure`), and a group not yet tied to the body. A
        group is tied when `tie_root` or more of its markers are labelled together (a rigid placement), or when
        its stable pairs to tied groups' labelled tracks keep `tie_pairs` or more (1 for a segment labelled
        whole) within `tie_gate` of their gate and break at most one in `tie_ratio` of those kept; once tied it
        stays so while it holds labels. In a pose far from the learned one a triangle may be placed on another
        limb's tracks, or a marker grown from a mirrored head: nothing ties them to the body, so they wait for
        what does (×1.0 from frame 500: a shank on the right arm)."""
        c = self.config
        if c.tie_pairs <= 0:
            return self._unsure
        if self._changes == self._tie_changes and not self._unsure:
            return set()  # no label changed since every group was tied
        groups = {int(g) for g in self._group[list(self.label_of.values())].tolist()}
        self._tied &= groups
        if groups <= self._tied and not self._unsure:
            self._tie_changes = self._changes
            return set()
        _n, where = self._labelled_where(ids[measured], p[measured])
        g = self._group
        have = np.flatnonzero(np.isfinite(where[:, 0]))
        count = np.bincount(g[have], minlength=self._n_groups)
        for grp in groups - self._tied:
            if grp not in self._unsure and count[grp] >= c.tie_root:
                self._tied.add(grp)
        dev = _deviation_mm(where, self._edge_a, self._edge_b, self._edge_expect)
        cross = np.isfinite(dev) & ~self._edge_hard
        off = dev > self._edge_gate
        near = dev <= c.tie_gate * self._edge_gate
        ga, gb = g[self._edge_a], g[self._edge_b]
        grew = True
        while grew:
            grew = False
            tied = np.zeros(self._n_groups, dtype=bool)
            tied[list(self._tied)] = True
            for grp in groups - self._tied - self._unsure:
                link = cross & (((ga == grp) & tied[gb]) | ((gb == grp) & tied[ga]))
                kept = int(np.count_nonzero(link & near))
                broken = int(np.count_nonzero(link & off))
                whole = count[grp] == self._group_size[grp] > 1  # every marker of its segment labelled
                if kept >= (1 if whole else c.tie_pairs) and broken * c.tie_ratio <= kept:
                    self._tied.add(grp)
                    grew = True
        return (groups - self._tied) | self._unsure

    def _label(self, ids: IntArray, p: FloatArray) -> None:
        marks = self._marks_of(ids)
        labelled = marks >= 0
        n_labelled = int(np.count_nonzero(labelled))
        if n_labelled:
            changes = self._changes
            if n_labelled == ids.size:
                self._check(ids, p, marks)
            else:
                self._check(ids[labelled], p[labelled], marks[labelled])
            if self._changes != changes:  # a label taken off or swapped
                labelled = self._marks_of(ids) >= 0
                n_labelled = int(np.count_nonzero(labelled))
        self._n_labelled = n_labelled  # (`_rivals`: the labels may grow below, never past those seen)
        if n_labelled == ids.size or n_labelled == len(self.names):
            return  # every track labelled, or every label held by a track seen now: nothing free
        free = self._free_labels(ids)
        if not free.size:
            return
        key = (frozenset(ids[~labelled].tolist()), frozenset(free.tolist()))
        # Whole segments are searched from the first frame on, every frame while under half the tracks seen
        # carry a label (a subject walking in), then every `seed_every` frames.
        periodic = self._frames % self.config.seed_every == 1 or (
            self.config.seed_eager and 2 * n_labelled < ids.size
        )
        if key == self._last_key and not periodic:
            return  # nothing changed since the last attempt: try again at the next period
        self._last_key = key
        if periodic and self._lone is not None and self.config.challenge_lone:
            self._challenge(ids, p)
        if periodic and n_labelled == 0 and not self.holder and self.config.body_start:
            self._body_start(ids, p)
        else:
            self._grow_and_seed(ids, p, periodic)
        if self._unsure:  # a segment seeded now is told from its mirror image in this frame when it can be
            self._turn(self._labelled_where(ids, p)[1])

    def _grow_and_seed(self, ids: IntArray, p: FloatArray, periodic: bool) -> None:
        """Steps 2 and 3: labels grown from the labelled tracks, then (`periodic`) whole segments searched."""
        self._predict_from_neighbours(ids, p)
        self._grow(ids, p)
        # A segment seeded narrows the scale range and anchors its neighbours: search the rest again at once
        # (a subject walking in is labelled in this frame, not over the next ones).
        for _ in range(self.config.seed_passes if periodic else 0):
            if not self._seed(ids, p):
                break
            if self.config.seed_predict:
                self._predict_from_neighbours(ids, p, grown_only=True)
            self._grow(ids, p)
        if self.config.complete and self._complete(ids, p):
            self._grow(ids, p)

    # --- 3d. a rival start ----------------------------------------------------------------------------------

    def _rivals(self, fused: FusedFrame, ids: IntArray, p: FloatArray, measured: NDArray[np.bool_]) -> None:
        """Step 3d: a first labelling in a pose far from the learned one may hold a few segments placed wrong (a
        head mirrored, a shank on an arm), which block the right placement of the rest; the same search started
        some frames later, in another pose, often labels the whole body. While this labeller's labels have
        covered under `rival_complete` of the tracks seen (at most the set's markers) for `rival_every` frames,
        in the first `rival_window` frames after labels were first held, a rival (a fresh labeller) runs beside
        it. Its labels replace this one's (whole: the two are never mixed) when over its last `rival_recent`
        frames they held `rival_gain` more per frame (labelled tracks − 2 per segment pair broken between them:
        the segments' own pairs, as pairs across segments were learned in one pose) and label at least as many
        tracks now: a rival labels in steps, so its last frames, not its first, judge it. One that has not won
        in `rival_trial` frames gives way to the next."""
        if not self.label_of:
            self._body_since, self._rival = -1, None
            return
        if self._body_since < 0:
            self._body_since = self._short_since = self._frames
        c = self.config
        if self._rival is None:
            if self._frames - self._body_since > c.rival_window:
                return
            if self._n_labelled >= c.rival_complete * min(int(np.count_nonzero(measured)), len(self.names)):
                self._short_since = self._frames
                return
            if self._frames - self._short_since < c.rival_every:
                return
            rival = copy.copy(self)  # the marker set's tables are shared; the state is its own (`reset`)
            rival.config = replace(c, rival_restart=False)
            rival._changes, rival._turn_changes, rival.rivals_taken = 0, -1, 0
            rival.reset()  # (its frames count on from ours)
            self._rival = (rival, [], [])
        rival, mine, theirs = self._rival
        rival.step(fused)
        ids, p = ids[measured], p[measured]
        mine.append(self._frame_score(ids, p))
        theirs.append(rival._frame_score(ids, p))
        k = c.rival_recent
        if len(mine) < k:
            return
        better = sum(theirs[-k:]) >= sum(mine[-k:]) + k * c.rival_gain and theirs[-1] >= mine[-1]
        if better:
            self._restore(rival._snapshot())
            self._last_key = None
            self.rivals_taken += 1
        if better or len(mine) >= c.rival_trial:
            self._rival = None

    def _frame_score(self, ids: IntArray, p: FloatArray) -> float:
        """This frame's labels of the tracks `ids` as one body (`_body_score` on the segments' own pairs only):
        labelled tracks − 2 per segment pair broken."""
        n, where = self._labelled_where(ids, p)
        if n == 0:
            return 0.0
        _seen, off = self._edges_off(where)
        return float(n - 2 * np.count_nonzero(off & self._edge_hard))

    # --- 3c. a body-wide start ----------------------------------------------------------------------------

    def _snapshot(self) -> tuple[Any, ...]:
        return (
            dict(self.label_of),
            dict(self.holder),
            self._strikes.copy(),
            self.seg_scale.copy(),
            dict(self._pending),
            self._lone,
            self._changes,
            self._placed,
            dict(self._loose_tried),
            set(self._unsure),
            set(self._tied),
        )

    def _restore(self, snap: tuple[Any, ...]) -> None:
        label_of, holder, strikes, scale, pending, lone, changes, placed, tried, unsure, tied = snap
        self.label_of, self.holder, self._strikes = dict(label_of), dict(holder), strikes.copy()
        self.seg_scale, self._pending, self._lone = scale.copy(), dict(pending), lone
        self._changes, self._placed, self._loose_tried = changes, placed, dict(tried)
        self._unsure, self._tied, self._tie_changes = set(unsure), set(tied), -1
        self._refresh()

    def _starts(self, ids: IntArray, p: FloatArray) -> list[tuple[dict[int, int], int, float]]:
        """The ways labelling may start with nothing labelled: each segment's placement that wins alone
        (`_seed_segment`: marker → row, its segment, its scale) and the two-segment one (`_joint_search`, -1)."""
        out: list[tuple[dict[int, int], int, float]] = []
        none, empty = np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        for s, idx in enumerate(self._seg_idx):
            if idx.size < 4:  # a triangle or pair alone never starts (`_seed`)
                continue
            best = self._seed_segment(s, p, none, empty)
            if best is not None:
                mapping, scale = best
                out.append(({int(idx[k]): u for k, u in enumerate(mapping.tolist()) if u >= 0}, s, scale))
        joint = self._joint_search(p)
        if joint is not None:
            out.append((joint, -1, math.nan))
        return out

    def _labelled_where(self, ids: IntArray, p: FloatArray) -> tuple[int, FloatArray]:
        """The tracks `ids` at `p` that carry a label: how many, and their positions as `_where` gives them."""
        rows, marks, _free = self._split(ids)
        return int(rows.size), self._where(marks, p[rows])

    def _body_score(self, ids: IntArray, p: FloatArray) -> tuple[int, int]:
        """How the labels of the tracks `ids` hold together as one body: (labelled tracks, stable pairs between
        them broken)."""
        n, where = self._labelled_where(ids, p)
        _seen, off = self._edges_off(where)
        return n, int(off.sum())

    def _body_start(self, ids: IntArray, p: FloatArray) -> None:
        """Step 3c: nothing labelled. The usual search (`_grow_and_seed`) first; when its labels are not yet a
        body (under `body_start_share` of the set's markers, or a stable pair between them broken) and two ways
        to start (`_starts`) disagree (`_against`), each is grown too, in a sandbox (the labeller's state saved
        and put back), and the one whose labels hold together best (labelled tracks − 2 per pair broken) is
        kept: a segment that wins alone in a pose far from the learned one (a head on the pelvis of a subject
        upside down) grows a few segments around it; the right start grows the body. Labels that break
        `body_reject_broken` pairs between them are not kept at all."""
        snap = self._snapshot()
        self._grow_and_seed(ids, p, True)
        n, broken = self._body_score(ids, p)
        if broken == 0 and n >= self.config.body_start_share * len(self.names):
            return  # the usual case: the body labelled at once
        usual = (n - 2.0 * broken, broken, self._snapshot())
        self._restore(snap)
        starts = self._starts(ids, p)
        if all(self._against(a[0], b[0], p) != 1 for a, b in itertools.combinations(starts, 2)):
            best = usual  # every way to start places one body: the usual search's labels
        else:
            scored = [usual]
            for start in starts:
                self._restore(snap)
                self._take(ids, start)
                self._grow_and_seed(ids, p, True)
                n, broken = self._body_score(ids, p)
                scored.append((n - 2.0 * broken, broken, self._snapshot()))
            best = max(scored, key=lambda x: x[0])  # the first of the best: the usual one on a tie
        # labels that break `body_reject_broken` stable pairs between them are no body: none, searched again
        reject = 0 < self.config.body_reject_broken <= best[1]
        self._restore(snap if reject else best[2])

    def _take(self, ids: IntArray, start: tuple[dict[int, int], int, float]) -> None:
        """Label a placement (marker → row of `ids`; a segment seeded alone with its scale, or -1 and NaN)."""
        marks_of, s, scale = start
        if s >= 0:
            self._lone = (s, self._frames)
            self.seg_scale[s] = scale
        for m, u in marks_of.items():
            self._assign(int(ids[u]), m)
        self._unsure |= {int(self.seg_of[m]) for m in marks_of} & self._mirrored_segs
        self._refresh()

    # --- 1. check ------------------------------------------------------------------------------------------

    def _scale_of(self, marks: IntArray) -> tuple[FloatArray, FloatArray]:
        """Per marker: its segment's scale (else the median of those known, else 1) and the extra relative
        tolerance (0 when its own segment's scale is known)."""
        known = self.seg_scale[np.isfinite(self.seg_scale)]
        default = _median(known) if known.size else 1.0
        seg = self.seg_of[marks]
        own = np.where(seg >= 0, self.seg_scale[np.maximum(seg, 0)], np.nan)
        extra = np.where(np.isfinite(own), 0.0, 0.03 if known.size else self.config.unknown_scale_rel)
        return np.where(np.isfinite(own), own, default), extra

    def _refresh(self) -> None:
        """Expected distances and tolerances (M, M) of every pair for the present segment scales."""
        c = self.config
        if kernels.active():  # the same tables, compiled
            self._expect, self._tol, self._edge_expect, self._edge_gate = kernels.label_tables(
                self.seg_scale, self.seg_of, (c.tol_rel, c.tol_scales, c.tol_mm, c.unknown_scale_rel),
                (self.d_mm, self.hard, self._sd_term, self._soft_rel), (self._edge_a, self._edge_b),
            )  # fmt: skip
            self._edge_tables()
            return
        s, e = self._scale_of(np.arange(len(self.names)))
        rel = c.tol_rel + np.maximum.outer(e, e) + self._soft_rel
        pair_scale = 0.5 * (s[:, None] + s[None, :])
        self._expect = pair_scale * self.d_mm
        # A segment pair's learned spread and relative tolerance grow with the subject (a ×1.15 subject's shoulder
        # moves 15 % further on its upper arm); a smaller subject keeps the learned ones (never tighter than
        # learned), and so do the pairs across segments (evidence, not law: wider, they confirm turned placements).
        grow = np.where(self.hard, np.maximum(pair_scale, 1.0), 1.0) if c.tol_scales else 1.0
        self._tol = c.tol_mm + grow * (self._sd_term + rel * self.d_mm)
        # the same per edge, for the check of every frame (`_check`)
        self._edge_expect = self._expect[self._edge_a, self._edge_b]
        self._edge_gate = 1.5 * self._tol[self._edge_a, self._edge_b]
        self._edge_tables()

    def _edge_tables(self) -> None:
        self._edges = (self._edge_a, self._edge_b, self._edge_hard, self._edge_expect, self._edge_gate)
        h = self._edge_hard  # the pairs inside a segment (`_swap_loose`)
        self._hard_edges = (self._edge_a[h], self._edge_b[h], self._edge_expect[h], self._edge_gate[h])

    def _tolerance(self, a: IntArray, b: IntArray) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """Expected distances (A, B), their tolerances and the rigid mask of markers `a` × `b`."""
        ix = np.ix_(a, b)
        return self._expect[ix], self._tol[ix], self.rigid[ix]

    def _check_counts(self, where: FloatArray) -> IntArray:
        """`_check`'s NumPy reference (`mvcap.kernels.label_check` the compiled one): per marker the rigid pairs
        (edges) to the labelled `where` (M, 3) kept and broken; the strikes of the suspects grow, others go to 0.
        Returns each marker's segment pairs broken (M,)."""
        m = len(self.names)
        a, b, hard = self._edge_a, self._edge_b, self._edge_hard
        seen, off = self._edges_off(where)
        # Per marker, its seen edges counted by kind (one bincount): kept or broken, across or inside a segment.
        kind = (2 * off + hard)[seen] * m
        counts = np.bincount(np.concatenate([kind + a[seen], kind + b[seen]]), minlength=4 * m).reshape(4, m)
        s_good, h_good, s_bad, h_bad = counts[0], counts[1], counts[2], counts[3]
        # A track breaking its own segment, or a whole segment sitting where its neighbours say it is not.
        suspect = ((h_bad >= 1) & (h_bad > h_good)) | ((s_bad >= _SOFT_BAD) & (s_bad > 2 * s_good + h_good))
        self._strikes = np.where(suspect, self._strikes + 1, 0)
        return np.asarray(h_bad, dtype=np.int64)

    def _edges_off(self, where: FloatArray) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        """Per rigid pair (edge) between the labelled `where` (M, 3; NaN none): both ends seen, and its distance
        off the expected beyond its gate (False where unseen)."""
        off = _deviation_mm(where, self._edge_a, self._edge_b, self._edge_expect)
        return np.isfinite(off), off > self._edge_gate

    def _check(self, ids: IntArray, p: FloatArray, marks: IntArray | None = None) -> None:
        if marks is None:  # the labels of `ids` (the caller's, when it has them)
            marks = np.array([self.label_of[i] for i in ids.tolist()], dtype=np.int64)
        where = self._where(marks, p)
        if kernels.active():  # the same counts and strikes, compiled
            h_bad = kernels.label_check(where, self._edges, self._strikes, _SOFT_BAD)
        else:
            h_bad = self._check_counts(where)
        if h_bad.any():  # (counts: never negative)
            self._swap(marks, where, np.flatnonzero(h_bad))
        c = self.config
        if c.swap_loose > 0 and self._frames % c.swap_loose_period == 1:
            self._swap_loose(marks, where, h_bad)
        if (
            self._symmetries
            and self.config.turn_segments
            and (self._frames % self.config.seed_every == 1 or self._changes != self._turn_changes)
        ):
            self._turn(where)  # periodically, and in the frame after labels changed
            self._turn_changes = self._changes
        if self._strikes.max() >= self.config.strikes:
            for mark in np.flatnonzero(self._strikes >= self.config.strikes).tolist():
                track = self.holder.get(mark)
                if track is not None:
                    self._unlabel(track)
        if self._frames % 10 == 1:
            self._update_scales(marks, p)

    def _where(self, marks: IntArray, p: FloatArray) -> FloatArray:
        """(M, 3) the positions `p` (N, 3) of the labelled markers `marks` (N,), NaN for every other marker."""
        where = self._unseen.copy()
        where[marks] = p
        return where

    def _costs(self, x: FloatArray, cand: IntArray, where: FloatArray, skip: IntArray) -> FloatArray:
        """Cost (X, K) of positions `x` (X, 3) as markers `cand` (K,): the sum over their rigid pairs to the
        labelled markers `where` (M, 3; NaN none), those in `skip` left out, of min(residual / tolerance, 3)²."""
        ok = np.all(np.isfinite(where), axis=1)
        ok[skip] = False
        k = np.flatnonzero(ok)
        d = np.linalg.norm(x[:, None, :] - where[k][None, :, :], axis=2)  # (X, P)
        expect, tol = self._expect[np.ix_(cand, k)], self._tol[np.ix_(cand, k)]  # (K, P)
        res = np.minimum(np.abs(d[:, None, :] - expect[None, :, :]) / tol[None, :, :], 3.0) ** 2
        return np.asarray(np.where(self.rigid[np.ix_(cand, k)][None, :, :], res, 0.0).sum(axis=2))

    def _pair_costs(self, a: int, cand: IntArray, where: FloatArray) -> tuple[FloatArray, FloatArray]:
        """`_costs` of each pair (a, b), b in `cand` (n,), as labelled and swapped, for all b at once: the costs
        (n,) of the two tracks as they are labelled (a as a, b as b) and as swapped (a as b, b as a), each
        against the labelled markers but a and b; the same sums as `_costs` pair by pair (the same bits)."""
        if kernels.active() and len(self.names) <= _COMPILED_MAX_MARKERS:
            return kernels.pair_costs(a, cand, where, (self._expect, self._tol, self.rigid))
        lab = np.flatnonzero(np.all(np.isfinite(where), axis=1))
        keep = (lab[None, :] != a) & (lab[None, :] != cand[:, None])  # (n, P): the partners of each pair
        k = np.broadcast_to(lab, keep.shape)[keep].reshape(cand.size, -1)  # (n, P − 2), ascending
        d_a = np.linalg.norm(where[a] - where[k], axis=2)  # (n, P − 2): track a to the partners
        d_b = np.linalg.norm(where[cand][:, None, :] - where[k], axis=2)  # track b
        col = cand[:, None]
        e_a, t_a, r_a = self._expect[a][k], self._tol[a][k], self.rigid[a][k]  # as marker a
        e_b, t_b, r_b = self._expect[col, k], self._tol[col, k], self.rigid[col, k]  # as marker b

        def cost(d: FloatArray, e: FloatArray, t: FloatArray, r: NDArray[np.bool_]) -> FloatArray:
            res = np.minimum(np.abs(d - e) / t, 3.0) ** 2
            return np.asarray(np.where(r, res, 0.0).sum(axis=1))

        now = cost(d_a, e_a, t_a, r_a) + cost(d_b, e_b, t_b, r_b)
        swapped = cost(d_a, e_b, t_b, r_b) + cost(d_b, e_a, t_a, r_a)
        return now, swapped

    def _swap_loose(self, marks: IntArray, where: FloatArray, h_bad: IntArray) -> None:
        """Two markers of one segment exchanged so that no pair of it breaks (a foot's toe and 5th metatarsal,
        their distances to the ankle 24 mm apart where a pair's gate is ~28 mm): every `swap_loose_period` frames,
        a segment with a pair off by over `swap_loose` of its gate is fitted (proper similarity, `_fit_placements`)
        as labelled and with each two of its labelled markers exchanged (the same tracks again only after
        `swap_loose_every` frames); the best exchange is made when its RMS is under `swap_loose_ratio` of the
        labelled one's and within `fit_rms_mm` at its scale."""
        c = self.config
        a, b, expect, gate = self._hard_edges
        loose = _deviation_mm(where, a, b, expect) > c.swap_loose * gate  # (False where unseen: NaN)
        if not loose.any():
            return
        no_anchor = np.zeros(0, dtype=np.int64)
        for s in set(self.seg_of[a[loose]].tolist()):
            idx = self._seg_idx[s]
            got = np.all(np.isfinite(where[idx]), axis=1)
            if idx.size < 4 or got.sum() < 4:
                continue
            # once per `swap_loose_every` frames a segment whose tracks keep their labels (a limb that bends)
            held = tuple(self.holder.get(int(m), -1) for m in idx.tolist())
            last = self._loose_tried.get(s)
            if last is not None and last[1] == held and self._frames - last[0] < c.swap_loose_every:
                continue
            self._loose_tried[s] = (self._frames, held)
            q = np.where(got[:, None], where[idx], 0.0)
            pairs = self._exchanges_worth_fitting(idx, got, q)
            if not pairs:
                continue
            sel = _transposed(np.where(got, np.arange(idx.size), -1), pairs)
            scale, rms, *_ = self._fit_placements(s, sel, q, no_anchor, np.zeros((0, 3)))
            best = 1 + int(np.argmin(rms[1:]))
            if rms[best] < c.swap_loose_ratio * rms[0] and rms[best] <= c.fit_rms_mm * scale[best]:
                i, j = pairs[best - 1]
                self._exchange(int(idx[i]), int(idx[j]), where)

    def _exchanges_worth_fitting(
        self, idx: IntArray, got: NDArray[np.bool_], q: FloatArray
    ) -> list[tuple[int, int]]:
        """`_swap_loose`'s cheap first test: the exchanges (i, j) of segment markers `idx` (k,; `got` seen, at
        `q` (k, 3)) that cut its pairs' cost (Σ min(|d − expected| / tolerance, 3)² over its seen pairs) by at
        least `swap_loose_ratio`: a limb that bends is helped by none, so it is not fitted."""
        c = self.config
        seen = np.flatnonzero(got)
        pairs = list(itertools.combinations(seen.tolist(), 2))
        perms = _transposed(np.arange(idx.size), pairs)
        d = np.linalg.norm(q[:, None] - q[None], axis=2)  # (k, k) between the tracks
        expect, tol = self._expect[np.ix_(idx, idx)], self._tol[np.ix_(idx, idx)]
        upper = np.triu(np.outer(got, got), 1)
        res = np.minimum(np.abs(d[perms[:, :, None], perms[:, None, :]] - expect) / tol, 3.0) ** 2
        cost = np.where(upper, res, 0.0).sum(axis=(1, 2))
        return [
            p for p, cp in zip(pairs, cost[1:].tolist(), strict=True) if cp < c.swap_loose_ratio * cost[0]
        ]

    def _swap(self, marks: IntArray, where: FloatArray, bad: IntArray) -> None:
        """Two labelled tracks the tracker swapped (an ID taking its neighbour's blob after an occlusion): each
        track breaking a segment pair is tried as each labelled marker of its segment or near it; when the two
        fit far better swapped than as labelled, their labels change places (both rigid fits say so: no
        guess)."""
        c = self.config
        if kernels.active() and len(self.names) <= _COMPILED_MAX_MARKERS:  # the same loop, compiled
            tables = (self._expect, self._tol, self.rigid)
            for a, b in kernels.label_swaps(where, bad, self._swap_near, tables, (c.swap_gain, c.swap_ratio)):
                self._exchange(a, b, where)
            return
        done: set[int] = set()
        seen = np.isfinite(where).all(axis=1)  # a swap exchanges two seen rows: the same rows stay seen
        for a in bad.tolist():
            if a in done or a not in self.holder:
                continue
            cand = np.flatnonzero(self._swap_near[a] & seen)  # a seen marker is a labelled track's
            if done:
                cand = np.array([b for b in cand.tolist() if b not in done], dtype=np.int64)
            if not cand.size:
                continue
            now_all, swapped_all = self._pair_costs(a, cand, where)
            fits = (now_all - swapped_all > c.swap_gain) & (swapped_all < c.swap_ratio * now_all)
            for n in np.flatnonzero(fits)[:1].tolist():  # the first candidate that fits far better swapped
                b = int(cand[n])
                self._exchange(a, b, where)
                done.update((a, b))

    def _exchange(self, a: int, b: int, where: FloatArray) -> None:
        """Markers `a` and `b` (both labelled) exchange their tracks; `where` (M, 3) follows."""
        ta, tb = self.holder[a], self.holder[b]
        self._assign(ta, b)
        self._assign(tb, a)
        self._strikes[[a, b]] = 0
        where[[a, b]] = where[[b, a]]

    def _turn(self, where: FloatArray) -> None:
        """A labelled segment on its mirror image or otherwise permuted (its shape kept: a flat head seeded
        turned over, its left and right exchanged, while the subject stood upside down): its labels permuted when
        its stable pairs to the labelled tracks of other segments (`where` (M, 3), NaN none) fit far better so
        (`swap_ratio`, `swap_gain`, as `_swap`)."""
        c = self.config
        refuted = dict.fromkeys(self._unsure, True)  # each is told apart when every symmetry of it is refuted
        turned_now: set[int] = set()
        for s, symmetry in zip(self._symmetry_seg, self._symmetries, strict=True):
            idx, both, near, _soft = symmetry
            k = idx.size
            if kernels.active() and k * near.size <= _COMPILED_MAX_TERMS:
                now, turned = kernels.turn_costs(where, symmetry, (self._expect, self._tol))
            else:
                now, turned = self._turn_costs(where, symmetry)
            if s in refuted and not turned - now > c.turn_confirm:
                refuted[s] = False
            if now - turned > c.swap_gain and turned < c.swap_ratio * now:
                x = where[idx]
                seen = np.isfinite(x).all(axis=1)
                tracks = [self.holder[int(m)] for m in idx[seen].tolist()]
                for track, mark in zip(tracks, both[k:][seen].tolist(), strict=True):
                    self._assign(track, int(mark))
                self._strikes[idx] = 0
                where[both[k:][seen]] = x[seen]
                turned_now.add(s)  # turned on the evidence of its pairs: told apart
        self._unsure = {s for s, told in refuted.items() if not told and s not in turned_now}

    def _turn_costs(
        self, where: FloatArray, symmetry: tuple[IntArray, IntArray, IntArray, NDArray[np.bool_]]
    ) -> tuple[float, float]:
        """`_turn`'s costs, the NumPy reference of `mvcap.kernels.turn_costs` (the same bits): a segment's stable
        pairs to the labelled markers of other segments (Σ min(z, 3)²), as labelled and permuted."""
        idx, both, near, soft = symmetry
        x = where[idx]  # (k, 3): the segment's tracks, NaN unlabelled
        d = np.linalg.norm(x[:, None, :] - where[near][None, :, :], axis=2)  # (k, P), NaN unlabelled
        ix = np.ix_(both, near)
        res = np.abs(np.concatenate([d, d]) - self._expect[ix]) / self._tol[ix]  # (2k, P): as is, permuted
        cost = np.where(soft & np.isfinite(res), np.minimum(res, 3.0) ** 2, 0.0)
        k = idx.size
        return float(cost[:k].sum()), float(cost[k:].sum())

    def _update_scales(self, marks: IntArray, p: FloatArray) -> None:
        """Each segment's scale from its labelled tracks `p` (N, 3) of markers `marks` (N,): the median ratio
        measured / learned of its pairs over 30 mm that keep their tolerance, smoothed (0.7 old, 0.3 new)."""
        where = self._where(marks, p)
        a, b = self._scale_a, self._scale_b  # a segment's pairs over 30 mm, each once
        if kernels.active():  # the same medians, compiled
            kernels.label_scales(
                where, (a, b), (self._expect, self._tol, self.d_mm), self.seg_of, self.seg_scale
            )
            self._refresh()
            return
        dist = np.linalg.norm(where[a] - where[b], axis=1)
        good = np.abs(dist - self._expect[a, b]) <= self._tol[a, b]  # NaN (a marker unlabelled): False
        if good.any():
            # Per segment, the median of its good pairs' ratios measured / learned (all segments at once: sorted
            # by segment then ratio, the middle one or the mean of the middle two, as `np.median`).
            group, ratio = self.seg_of[a[good]], dist[good] / self.d_mm[a[good], b[good]]
            order = np.lexsort((ratio, group))
            group, ratio = group[order], ratio[order]
            first = np.flatnonzero(np.concatenate(([True], group[1:] != group[:-1])))  # each segment's run
            segs, count = group[first], np.diff(np.append(first, group.size))
            mid = first + count // 2
            median = np.where(count % 2 == 1, ratio[mid], (ratio[mid - 1] + ratio[mid]) / 2.0)
            old = self.seg_scale[segs]
            self.seg_scale[segs] = np.where(np.isfinite(old), 0.7 * old + 0.3 * median, median)
        self._refresh()

    def _unlabel(self, track_id: int) -> None:
        self._changes += 1
        m = self.label_of.pop(track_id, None)
        if m is not None:
            self._strikes[m] = 0
            if self.holder.get(m) == track_id:
                del self.holder[m]

    def _assign(self, track_id: int, mark: int) -> None:
        self._changes += 1
        old = self.holder.get(mark)
        if old is not None:
            self.label_of.pop(old, None)
        self._unlabel(track_id)
        self.label_of[track_id] = mark
        self.holder[mark] = track_id

    # --- 2. grow -------------------------------------------------------------------------------------------

    def _free_labels(self, ids: IntArray) -> IntArray:
        """The marker indices held by no track among `ids` (free to be given)."""
        present = set(ids.tolist())
        return np.array(
            [m for m in range(len(self.names)) if self.holder.get(m) not in present], dtype=np.int64
        )

    def _split(self, ids: IntArray) -> tuple[IntArray, IntArray, IntArray]:
        """Rows labelled, their marker indices, and rows unlabelled."""
        all_marks = self._marks_of(ids)
        lab = all_marks >= 0
        return np.flatnonzero(lab), all_marks[lab], np.flatnonzero(~lab)

    def _marks_of(self, ids: IntArray) -> IntArray:
        """The marker index of each track of `ids` (N,), -1 where it has no label."""
        get = self.label_of.get
        return np.array([get(i, -1) for i in ids.tolist()], dtype=np.int64)

    def _given_split(self, ids: IntArray, p: FloatArray) -> tuple[IntArray, IntArray, IntArray]:
        """`_split` with the rows whose labels are held, not given out (`_hidden`), left out of the labelled
        ones (still not free). (`_grow` keeps them: a flat segment held is told from its mirror image by the
        segments grown beside it, ×1.1 from frame 550: 0 → 2.08 % wrong without.)"""
        rows, marks, free_rows = self._split(ids)
        if not rows.size:
            return rows, marks, free_rows
        hidden = self._hidden(ids, p, np.ones(ids.size, dtype=bool))
        if hidden:
            given = ~np.isin(self._group[marks], list(hidden))
            rows, marks = rows[given], marks[given]
        return rows, marks, free_rows

    def _grow(self, ids: IntArray, p: FloatArray) -> None:
        for _ in range(4):
            rows, marks, free_rows = self._split(ids)
            free = self._free_labels(ids)
            if not rows.size or not free_rows.size or not free.size:
                return
            ok, loose, cost, n_pairs = self._pair_fits(free, marks, p[free_rows], p[rows])
            per_label, per_track = loose.sum(axis=1), loose.sum(axis=0)
            take = ok & (per_label[:, None] == 1) & (per_track[None, :] == 1)
            if self.config.grow_pairs or self.config.grow_dominant:
                # Only labels of no segment or of one started: a lone label would keep its segment from being
                # searched whole (85_02 from frame 500: 15 % of its samples left unlabelled).
                started = self._started(free, marks)
                extra = np.zeros(take.shape, dtype=bool)
                if self.config.grow_dominant:
                    # ... agreeing closely on average with its pairs (a tenth of a tolerance² each)
                    close = cost <= self.config.dominant_mean * np.maximum(n_pairs, 1)[:, None]
                    enough = (n_pairs >= self.config.dominant_pairs)[:, None]
                    extra |= _dominant(ok, loose, cost, self.config.margin) & close & enough
                if self.config.grow_pairs:
                    extra |= _closed_pairs(ok, loose, per_label, per_track, cost, self.config.margin)
                take |= extra & started[:, None]
            hits = np.argwhere(take)
            if not hits.size:
                return
            for li, ui in hits.tolist():
                self._assign(int(ids[free_rows[ui]]), int(free[li]))

    def _started(self, free: IntArray, marks: IntArray) -> NDArray[np.bool_]:
        """Per free label: in no segment, or in one with a marker labelled (`marks`)."""
        seg = self.seg_of[free]
        return np.asarray((seg < 0) | np.isin(seg, self.seg_of[marks]))

    def _pair_fits(
        self, free: IntArray, marks: IntArray, q: FloatArray, anchors: FloatArray
    ) -> tuple[NDArray[np.bool_], NDArray[np.bool_], FloatArray, IntArray]:
        """Labels `free` × tracks at `q` (U, 3) against the labelled `marks` at `anchors` (A, 3): plausible at
        the gate and at the looser margin gate (L, U), the cost Σ min(z, 3)² over their stable pairs (L, U) and
        the number of those pairs per label (L,)."""
        expect, tol, _rigid = self._tolerance(free, marks)  # (L, A)
        dist = np.linalg.norm(q[:, None, :] - anchors[None, :, :], axis=2)  # (U, A)
        res = np.abs(dist[None, :, :] - expect[:, None, :]) / tol[:, None, :]  # (L, U, A)
        hard = self.hard[np.ix_(free, marks)][:, None, :]
        soft = self.soft[np.ix_(free, marks)][:, None, :]
        ok = _plausible(res, hard, soft, 1.0)
        loose = _plausible(res, hard, soft, 1.5)  # the margin: no rival may come even this close
        cost = np.where(hard | soft, np.minimum(res, 3.0) ** 2, 0.0).sum(axis=2)
        return ok, loose, cost, np.asarray((hard | soft).sum(axis=2)[:, 0], dtype=np.int64)

    def _complete(self, ids: IntArray, p: FloatArray) -> bool:
        """Step 2c: the last free labels of a labelled body, as one assignment. Each free label is costed on
        every free track by its stable pairs to the labelled tracks (as `_grow`), plausible ones only; the least
        costly assignment (Hungarian, a label may stay free at `complete_skip` per pair) gives each label of a
        started segment its track when, that pair forbidden, the next best assignment costs `margin` × as much
        plus 2 over the pairs that change. A torso that twists away from its learned shape fits no placement,
        but its markers' pairs to the body still tell them apart (×1.1 from frame 500: 150 frames unlabelled).
        True when a label was taken."""
        c = self.config
        rows, marks, free_rows = self._given_split(ids, p)
        free = self._free_labels(ids)
        if not free.size or not free_rows.size or 2 * rows.size < len(self.names):
            return False
        started = self._started(free, marks)
        if not started.any():
            return False
        ok, _loose, cost, n_pairs = self._pair_fits(free, marks, p[free_rows], p[rows])
        n_l, n_u = ok.shape
        if not ok[started].any():
            return False
        big = 1e9
        skip = c.complete_skip * np.maximum(n_pairs, 1).astype(np.float64)
        # Columns: the tracks, then one "stays free" column per label.
        full = np.full((n_l, n_u + n_l), big)
        full[:, :n_u] = np.where(ok, cost, big)
        full[np.arange(n_l), n_u + np.arange(n_l)] = skip

        def solve(
            m: FloatArray,
        ) -> IntArray:  # each label's column (always feasible: every label may stay free)
            r, col = linear_sum_assignment(m)
            out = np.empty(n_l, dtype=np.int64)
            out[r] = col
            return out

        best = solve(full)
        taken = False
        for li in np.flatnonzero(started & (best < n_u)).tolist():
            ui = int(best[li])
            other = full.copy()
            other[li, ui] = big
            alt = solve(other)
            moved = np.flatnonzero(alt != best)
            was = float(full[moved, best[moved]].sum())
            now = float(full[moved, alt[moved]].sum())
            if now >= c.margin * was + 2.0:
                self._assign(int(ids[free_rows[ui]]), int(free[li]))
                taken = True
        return taken

    def _predict_from_neighbours(self, ids: IntArray, p: FloatArray, grown_only: bool = False) -> None:
        """Step 2a: a free label whose learned neighbourhood has 3 or more partners labelled now is predicted
        by a similarity fit of that neighbourhood (a proper rotation: mirror images differ) and given to the
        one unlabelled track near the prediction, when no other track is nearly as near. `grown_only`: only
        labels in no segment or in one with a marker labelled (a lone label would keep its segment unseeded)."""
        c = self.config
        rows, marks, free_rows = self._split(ids)
        if not rows.size or not free_rows.size:
            return
        where = {int(m): int(r) for m, r in zip(marks.tolist(), rows.tolist(), strict=True)}
        started = set(self.seg_of[marks].tolist())
        q = p[free_rows]
        claims: dict[int, list[int]] = {}
        hoods = [(m, h[0], h[1]) for m, h in self._hoods.items()] + self._seg_hoods
        chosen: dict[int, set[int]] = {}  # marker -> the tracks its neighbourhood or segment predicts
        for mark, partners, template in hoods:
            if mark in where or (grown_only and self.seg_of[mark] >= 0 and self.seg_of[mark] not in started):
                continue
            have = [k for k, m in enumerate(partners.tolist()) if m in where]
            if len(have) < 3:
                continue
            src = template[1:][have]
            dst = p[[where[int(partners[k])] for k in have]]
            fit = _robust_fit(src, dst, c.fit_rms_mm)
            if fit is None:
                continue
            r, t, scale, rms = fit
            if not c.scale_min <= scale <= c.scale_max:
                continue
            pred = scale * template[0] @ r.T + t
            dist = np.linalg.norm(q - pred, axis=1)
            # A marker far from the partners fitted (a toe from the shank) is predicted less well: its gate
            # grows with that lever; the runner-up must still be a gate further than the nearest.
            lever = float(np.min(np.linalg.norm(dst - pred, axis=1)))
            gate = c.tol_mm + 2.0 * rms + c.lever_rel * lever
            order = np.argsort(dist)
            if dist[order[0]] > gate or (dist.size > 1 and dist[order[1]] < dist[order[0]] + gate):
                continue
            chosen.setdefault(mark, set()).add(int(order[0]))
        for mark, tracks in chosen.items():
            if len(tracks) == 1:  # two predictions onto two tracks: neither
                claims.setdefault(next(iter(tracks)), []).append(mark)
        for u, wanted in claims.items():
            if len(wanted) == 1:  # two labels predicted onto one track: neither
                self._assign(int(ids[free_rows[u]]), wanted[0])

    # --- 3. seed -------------------------------------------------------------------------------------------

    def _seed(self, ids: IntArray, p: FloatArray) -> bool:
        """Search whole segments none of whose markers is labelled now; True when one was labelled."""
        present = set(ids.tolist())
        held = {m for m, i in self.holder.items() if i in present}
        order = sorted(range(len(self._seg_idx)), key=lambda s: -len(self._seg_idx[s]))
        found = False
        for s in order:
            idx = self._seg_idx[s]
            if idx.size < 2 or held.intersection(idx.tolist()):
                continue
            rows, marks, free_rows = self._split(ids)
            if idx.size == 2:
                if (
                    self.config.seed_pairs
                    and rows.size
                    and self._seed_pair(s, ids, p, rows, marks, free_rows)
                ):
                    held.update(idx.tolist())
                    found = True
                continue
            if free_rows.size < 2:
                break
            if idx.size == 3 and not rows.size:
                continue  # a triangle alone is not enough: it needs labelled neighbours to confirm it
            # 2 tracks free (the rest labelled in this frame): no triangle, but maybe 2 of its markers
            best = self._seed_segment(s, p[free_rows], marks, p[rows]) if free_rows.size >= 3 else None
            if best is None:
                self._pending.pop(s, None)
                if (
                    self.config.seed_sub_pairs
                    and rows.size
                    and (
                        free_rows.size < 3 or not self._placed
                    )  # no triangle of it seen: its markers 2 or fewer
                    and self._seed_sub_pair(s, ids, p, rows, marks, free_rows)
                ):
                    held.update(idx.tolist())
                    found = True
                continue
            if self._take_segment(s, ids, free_rows, best):
                held.update(idx.tolist())
                found = True
        if not found and self.config.seed_joint and not held:
            found = self._seed_joint(ids, p)
        return found

    def _take_segment(self, s: int, ids: IntArray, free_rows: IntArray, best: tuple[IntArray, float]) -> bool:
        """Segment `s`'s winning placement `best` (mapping onto `free_rows`, scale) labelled once the same tracks
        have won `seed_confirm` searches in a row; True when labelled."""
        mapping, scale = best
        tracks = tuple(int(ids[free_rows[u]]) if u >= 0 else -1 for u in mapping.tolist())
        seen_before = self._pending.get(s, ((), 0))
        times = seen_before[1] + 1 if seen_before[0] == tracks else 1
        self._pending[s] = (tracks, times)
        if times < self.config.seed_confirm:
            return False
        del self._pending[s]
        idx = self._seg_idx[s]
        self._lone = (s, self._frames) if not self.holder else None
        for k, u in enumerate(mapping.tolist()):
            if u >= 0:
                self._assign(int(ids[free_rows[u]]), int(idx[k]))
        if s in self._mirrored_segs:
            self._unsure.add(s)
        self.seg_scale[s] = scale
        self._refresh()
        return True

    def _joint_candidates(self, s: int, q: FloatArray) -> tuple[IntArray, FloatArray, FloatArray] | None:
        """Segment `s`'s placements on the unlabelled tracks `q` as `_seed_joint` takes them: each fitting
        (proper similarity within the RMS bound), found `joint_short` markers short or fewer (3 at least),
        its cost (fit RMS in bounds, markers missing, the up for a flat segment that keeps it): the mappings
        (T, k), costs (T,) and scales (T,); None when there is none."""
        c, seg = self.config, self.markerset.segments[s]
        k = seg.template_mm.shape[0]
        lo, hi = self._scale_range()
        placed = self._placements(s, q, lo, hi)
        if placed is None:
            return None
        mappings, scales, _close = placed
        found = (mappings >= 0).sum(axis=1)
        sel = mappings[(found >= max(3, k - c.joint_short)) & (scales >= lo) & (scales <= hi)]
        if not sel.size:
            return None
        none = np.zeros(0, dtype=np.int64)
        scale, rms, up, _ok, _bad, _has = self._fit_placements(s, sel, q, none, np.zeros((0, 3)))
        n_got = (sel >= 0).sum(axis=1)
        cost = rms / (c.fit_rms_mm * scale) + (k - n_got)
        if np.isfinite(seg.up_spread_deg) and seg.up_spread_deg < c.up_spread_deg and self._planar[s]:
            cost = cost + up / c.up_deg
        fits = (rms <= c.fit_rms_mm * scale) & (scale >= lo) & (scale <= hi) & (cost <= c.seed_max_cost)
        if not fits.any():
            return None
        return sel[fits], cost[fits], scale[fits]

    def _against(self, joint: dict[int, int], now: dict[int, int], p: FloatArray) -> int:
        """A placement `joint` against labels `now` (both marker → row of `p`): 1 when it refutes them (a track
        of either as another marker, or the stable pairs between the two breaking more than they keep, two at
        least), -1 when it confirms them (`joint_confirm` pairs kept, none broken), else 0 (nothing between them
        to tell)."""
        if not _maps_agree(joint, now):
            return 1
        a = np.array(list(joint), dtype=np.int64)
        b = np.array(list(now), dtype=np.int64)
        expect, tol, _rigid = self._tolerance(a, b)
        d = np.linalg.norm(
            p[[joint[m] for m in a.tolist()]][:, None] - p[[now[m] for m in b.tolist()]][None], axis=2
        )
        soft = self.soft[np.ix_(a, b)]
        res = np.abs(d - expect) / tol
        kept, broken = int((soft & (res < 1.0)).sum()), int((soft & (res > 2.0)).sum())
        if broken >= 2 and broken > kept:
            return 1
        return -1 if kept >= self.config.joint_confirm and broken == 0 else 0

    def _seed_joint(self, ids: IntArray, p: FloatArray) -> bool:
        """Step 3b (`_joint_search`) on the unlabelled tracks `p` of `ids`: the joint placement labelled. True
        when labelled."""
        marks_of = self._joint_search(p)
        if marks_of is None:
            return False
        self._take(ids, (marks_of, -1, math.nan))
        return True

    def _joint_search(self, p: FloatArray) -> dict[int, int] | None:
        """Step 3b, a body-wide hypothesis for a subject none of whose segments is labelled and none of which
        decides alone (its first frame in view: the torso 4 of 6, the arm's 3-marker segment with no neighbour
        labelled): two segments placed together, each a fit (`_joint_candidates`) on other tracks, one of them
        whole, `joint_markers` markers or more at one scale, confirmed by `joint_confirm` or more stable pairs
        between them, breaking none, their mean min(z, 3)² within `joint_residual`; costed by both fits and those
        pairs' residuals. The least-cost pair is labelled when no other confirmed pair of placements (of any two
        segments) within `margin` of it places a marker on another track or a track as another marker (a twin,
        a turned arm: unlabelled). Two triangles alone (6 markers) are never enough: they fitted a pelvis and an
        arm on the ×0.85 subject's chest and shoulder. → marker → row of `p`, or None."""
        c = self.config
        cands: dict[int, tuple[IntArray, FloatArray, FloatArray]] = {}
        for s, idx in enumerate(self._seg_idx):
            if idx.size >= 3 and (got := self._joint_candidates(s, p)) is not None:
                cands[s] = got
        diff = p[:, None, :] - p[None, :, :]
        dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))  # (U, U)
        joints: list[tuple[float, int, int, IntArray, IntArray]] = []  # cost, s1, s2, mapping 1, mapping 2
        segs = sorted(cands)
        for i, s1 in enumerate(segs):
            for s2 in segs[i + 1 :]:
                i1, i2 = self._seg_idx[s1], self._seg_idx[s2]
                soft = self.soft[np.ix_(i1, i2)]  # (k1, k2)
                if int(soft.sum()) < c.joint_confirm:
                    continue
                (m1, c1, sc1), (m2, c2, sc2) = cands[s1], cands[s2]
                expect, tol, _rigid = self._tolerance(i1, i2)
                d = dist[
                    np.maximum(m1, 0)[:, :, None, None], np.maximum(m2, 0)[None, None, :, :]
                ]  # (T1,k1,T2,k2)
                d = np.moveaxis(d, 2, 1)  # (T1, T2, k1, k2)
                res = np.abs(d - expect) / tol
                pair = soft & (m1 >= 0)[:, None, :, None] & (m2 >= 0)[None, :, None, :]
                s_ok = (pair & (res < 1.0)).sum(axis=(2, 3))
                s_bad = (pair & (res > 2.0)).sum(axis=(2, 3))
                # the two placements on distinct tracks
                shared = (m1[:, None, :, None] == m2[None, :, None, :]) & (m1 >= 0)[:, None, :, None]
                # cost: the two fits' and their stable pairs' (Σ min(z, 3)², as the swap test)
                across = np.where(pair, np.minimum(res, 3.0) ** 2, 0.0).sum(axis=(2, 3))
                # one of the two whole, and the pairs between them agreeing closely (a quarter tolerance² each)
                whole = np.all(m1 >= 0, axis=1)[:, None] | np.all(m2 >= 0, axis=1)[None, :]
                ok = (s_ok >= c.joint_confirm) & (s_bad == 0) & ~shared.any(axis=(2, 3)) & whole
                ok &= across <= c.joint_residual * np.maximum(pair.sum(axis=(2, 3)), 1)
                # 7 markers or more between them (two triangles fit almost anything), at one scale (one body)
                ok &= ((m1 >= 0).sum(axis=1)[:, None] + (m2 >= 0).sum(axis=1)[None, :]) >= c.joint_markers
                ok &= np.abs(np.log(sc1[:, None] / sc2[None, :])) <= np.log(1.1)
                for t1, t2 in np.argwhere(ok).tolist():
                    joints.append((float(c1[t1] + c2[t2] + across[t1, t2]), s1, s2, m1[t1], m2[t2]))
        if not joints:
            return None
        joints.sort(key=lambda j: j[0])
        best = joints[0]
        marks_of = self._joint_map(best)
        for other in joints[1:]:
            if other[0] >= best[0] + c.margin:
                break
            if not _maps_agree(marks_of, self._joint_map(other)):
                return None  # two body-wide hypotheses fit alike: unlabelled rather than a guess
        return marks_of

    def _challenge(self, ids: IntArray, p: FloatArray) -> None:
        """A segment seeded alone (`_lone`) that no other segment has joined `challenge_frames` later (a pelvis
        placed on the head and shoulders of a subject upside down, which then refutes every right placement
        beside it): the body-wide search (`_joint_search`) over every track, its own too, at the unknown scale. A
        joint placement that refutes it (`_against`) replaces it; one that confirms it ends the challenges; with
        none, or nothing between them to tell, it is challenged again at the next search."""
        if self._lone is None:
            return
        seg, since = self._lone
        if any(self.seg_of[m] != seg for m in self.holder):
            self._lone = None  # others joined it (placed consistent with it)
            return
        if self._frames - since < self.config.challenge_frames:
            return
        if self._frames - since > self.config.challenge_window:
            self._lone = None
            return
        rows, marks, _free = self._split(ids)
        now = dict(zip(marks.tolist(), rows.tolist(), strict=True))
        if not now:
            return
        scales = self.seg_scale.copy()  # searched as with nothing labelled: its scale may be as wrong as it
        self.seg_scale[:] = np.nan
        self._refresh()
        joint = self._joint_search(p)
        verdict = 0 if joint is None else self._against(joint, now, p)
        if joint is None or verdict <= 0:
            self.seg_scale = scales
            self._refresh()
            if verdict < 0:
                self._lone = None  # the body-wide placement sits beside it as a body does: confirmed
            return
        self._lone = None
        for track in list(self.label_of):
            self._unlabel(track)
        self._take(ids, (joint, -1, math.nan))

    def _joint_map(self, joint: tuple[float, int, int, IntArray, IntArray]) -> dict[int, int]:
        """Marker → track row of a joint placement (`_seed_joint`)."""
        _cost, s1, s2, m1, m2 = joint
        out = {int(self._seg_idx[s1][k]): int(u) for k, u in enumerate(m1.tolist()) if u >= 0}
        out.update({int(self._seg_idx[s2][k]): int(u) for k, u in enumerate(m2.tolist()) if u >= 0})
        return out

    def _seed_pair(
        self, s: int, ids: IntArray, p: FloatArray, rows: IntArray, marks: IntArray, free_rows: IntArray
    ) -> bool:
        """A 2-marker segment (a toe and its foot marker, a knee and its shin) from its neighbours
        (`_best_pair`, each marker with 3 stable pairs to labelled tracks). True when labelled."""
        idx = self._seg_idx[s]
        got = self._best_pair(
            int(idx[0]),
            int(idx[1]),
            p,
            rows,
            marks,
            free_rows,
            self.config.pair_anchors,
            self.config.pair_chirality,
        )
        if got is None:
            return False
        self._assign(int(ids[free_rows[got[0]]]), int(idx[0]))
        self._assign(int(ids[free_rows[got[1]]]), int(idx[1]))
        return True

    def _seed_sub_pair(
        self, s: int, ids: IntArray, p: FloatArray, rows: IntArray, marks: IntArray, free_rows: IntArray
    ) -> bool:
        """A segment of 3+ markers that no triangle places (2 of a foot's 4 seen; with a triangle seen, the
        segment is left to its whole search: labelled in part, it would not be searched whole) from its neighbours as a pair
        of tracks: each of its rigid marker pairs (each marker with `sub_pair_anchors` stable pairs to labelled
        tracks) tried as `_best_pair` and kept when its tracks fit no other pair of the segment's markers nearly
        as well (`_refuted_otherwise`); labelled only when the pairs kept agree on the tracks (one label per
        track, one track per label), else unlabelled. True when labelled."""
        idx, c = self._seg_idx[s], self.config
        if (self.rigid[np.ix_(idx, marks)].sum(axis=1) < c.sub_pair_anchors).any():
            return False  # a marker of the segment that its neighbours cannot refute
        where = self._where(marks, p[rows])
        got: dict[int, int] = {}  # marker -> free row
        for i in range(idx.size):
            for j in range(i + 1, idx.size):
                a, b = int(idx[i]), int(idx[j])
                if not self.hard[a, b]:
                    continue
                pair = self._best_pair(a, b, p, rows, marks, free_rows, c.sub_pair_anchors)
                if pair is None or not self._refuted_otherwise(i, j, free_rows[list(pair)], p, where, idx):
                    continue
                for mark, u in ((a, pair[0]), (b, pair[1])):
                    if got.get(mark, u) != u:
                        return False  # two pairs that fit disagree: unlabelled
                    got[mark] = u
        if not got or len(set(got.values())) < len(got):
            return False
        for mark, u in got.items():
            self._assign(int(ids[free_rows[u]]), mark)
        return True

    def _refuted_otherwise(
        self, i: int, j: int, rows2: IntArray, p: FloatArray, where: FloatArray, idx: IntArray
    ) -> bool:
        """The two tracks `rows2` placed as segment markers `idx[i]`, `idx[j]`: True when, as every other ordered
        pair of the segment's markers, they cost (stable pairs to the labelled `where` and their own distance)
        `margin` × as much plus 2 (a wrist's two markers sit alike to the forearm: with one hidden, the other's
        track fits it as well)."""
        c = self.config
        cost = self._costs(p[rows2], idx, where, np.zeros(0, dtype=np.int64))  # (2, K)
        d = float(np.linalg.norm(p[rows2[0]] - p[rows2[1]]))
        ix = np.ix_(idx, idx)
        own = np.minimum(np.abs(d - self._expect[ix]) / self._tol[ix], 3.0) ** 2
        total = cost[0][:, None] + cost[1][None, :] + 3.0 * own  # (K as the first, K as the second)
        np.fill_diagonal(total, np.inf)
        best = float(total[i, j])
        total[i, j] = np.inf
        return float(total.min()) >= c.margin * best + 2.0

    def _best_pair(
        self,
        a: int,
        b: int,
        p: FloatArray,
        rows: IntArray,
        marks: IntArray,
        free_rows: IntArray,
        anchors: int,
        chiral: bool = False,
    ) -> tuple[int, int] | None:
        """Markers `a`, `b` (a rigid pair) placed on two unlabelled tracks: every ordered pair of them costed by
        its stable pairs to the labelled tracks and by its own distance; the best (free-row indices) when each
        marker has `anchors` stable pairs to labelled tracks, it fits (each pair within tolerance on average)
        and the runner-up (the same tracks swapped among them) costs `margin` × more, or (`chiral`) only those
        two tracks crossed come near and `_chiral_pair` tells them apart; else None."""
        c = self.config
        if free_rows.size < 2:
            return None
        idx = np.array([a, b], dtype=np.int64)
        where = self._where(marks, p[rows])
        q = p[free_rows]
        k = np.flatnonzero(np.all(np.isfinite(where), axis=1))
        n_pairs = self.rigid[np.ix_(idx, k)].sum(axis=1)  # (2,)
        if (n_pairs < anchors).any():
            return None
        cost = self._costs(q, idx, where, np.zeros(0, dtype=np.int64))  # (U, 2)
        d = np.linalg.norm(q[:, None, :] - q[None, :, :], axis=2)
        own = np.minimum(np.abs(d - self._expect[a, b]) / self._tol[a, b], 3.0) ** 2
        total = cost[:, 0][:, None] + cost[:, 1][None, :] + 3.0 * own  # (U as a, U as b)
        np.fill_diagonal(total, np.inf)
        flat = np.argsort(total, axis=None)[:2]
        if total.size < 2 or not np.isfinite(total.flat[flat[0]]):
            return None
        ua, ub = np.unravel_index(flat[0], total.shape)
        best, runner = float(total.flat[flat[0]]), float(total.flat[flat[1]])
        if best > float(n_pairs.sum()) * 0.5 or own[ua, ub] > 1.0:
            return None  # no pair of tracks fits it
        if runner < c.margin * best + 2.0:
            # The same two tracks crossed, alike in distances (a toe and its 5th metatarsal, 58 mm apart, 4-5 mm
            # apart in their distances to the ankle and heel): told apart by their shape with the rigid partners
            # labelled (a proper fit: a mirror image does not fit), when no other pair of tracks comes near.
            others = total.copy()
            others[ub, ua] = np.inf
            others[ua, ub] = np.inf
            if (
                not chiral
                or float(others.min()) < c.margin * best + 2.0
                or not self._chiral_pair(a, b, q[ua], q[ub], where)
            ):
                return None  # two fit alike: unlabelled rather than a guess
        return int(ua), int(ub)

    def _chiral_pair(self, a: int, b: int, qa: FloatArray, qb: FloatArray, where: FloatArray) -> bool:
        """Tracks `qa`, `qb` as markers `a`, `b` rather than crossed, by a proper similarity fit of `a`'s learned
        neighbourhood: `b` and 2 or more labelled partners rigid to both (`where`, NaN unlabelled) with the two
        tracks; True when it fits (RMS within `fit_rms_mm`, scale in range) and the crossed one fits worse by
        `margin` × + `tol_mm` (a flat or symmetric arrangement fits both: False)."""
        c = self.config
        hood = self._hoods.get(a)
        if hood is None or b not in hood[0].tolist():
            return False
        partners, template = hood
        seen = np.isfinite(where[partners]).all(axis=1)
        both = seen & self.rigid[a, partners] & self.rigid[b, partners]
        if int(np.count_nonzero(both)) < 2:
            return False
        src = np.vstack([template[0], template[1:][partners.tolist().index(b)], template[1:][both]])
        lo, hi = self._scale_range()
        rms: list[float] = []
        for x, y in ((qa, qb), (qb, qa)):
            dst = np.vstack([x, y, where[partners[both]]])
            r, t, scale = kabsch(src, dst, scale=True)
            err = np.linalg.norm(scale * src @ r.T + t - dst, axis=1)
            rms.append(float(np.sqrt(np.mean(err**2))) if lo <= scale <= hi else np.inf)
        return rms[0] <= c.fit_rms_mm and rms[1] >= c.margin * rms[0] + c.tol_mm

    def _scale_range(self) -> tuple[float, float]:
        c = self.config
        known = self.seg_scale[np.isfinite(self.seg_scale)]
        if known.size:
            med = _median(known)
            return max(c.scale_min, 0.9 * med), min(c.scale_max, 1.1 * med)
        return c.scale_min, c.scale_max

    def _placements(
        self, s: int, q: FloatArray, lo: float, hi: float
    ) -> tuple[IntArray, FloatArray, NDArray[np.bool_]] | None:
        """Segment `s`'s placements on the tracks `q` from each of its base triangles (`_predict`: mappings,
        scales, tracks near), each placement once; None when no triangle matches."""
        c, template = self.config, self.markerset.segments[s].template_mm
        k = template.shape[0]
        found_by: list[tuple[IntArray, FloatArray, NDArray[np.bool_]]] = []
        diff = q[:, None, :] - q[None, :, :]
        dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))  # (U, U), once for every base triangle
        for n, tri in enumerate(self._seed_bases[s]):
            if n and found_by and k > 4 and (found_by[0][0] >= 0).sum(axis=1).max() >= k - 1:
                break  # a 5+ marker segment: its other triangles only when its widest one finds no placement
            triples = _triangle_matches(template, tri, dist, c.seed_tol_mm, lo, hi)
            if triples.size:
                base = np.array(tri, dtype=np.int64)
                found_by.append(_predict(template, base, q, triples, 2.0 * c.fit_rms_mm, c.predict_ambiguous))
        if not found_by:
            return None
        mappings = np.concatenate([f[0] for f in found_by])
        scales = np.concatenate([f[1] for f in found_by])
        close = np.concatenate([f[2] for f in found_by])
        if len(found_by) > 1:  # the same placement found from two of its triangles: once
            _u, first = np.unique(mappings, axis=0, return_index=True)
            first = np.sort(first)
            mappings, scales, close = mappings[first], scales[first], close[first]
        return mappings, scales, close

    def _fit_placements(
        self, s: int, sel: IntArray, q: FloatArray, anchor_marks: IntArray, anchors: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, IntArray, IntArray, NDArray[np.bool_]]:
        """Every placement `sel` (T, k; -1 missing) of segment `s` on the tracks `q` fitted at once: the scale,
        RMS (mm) and up's angle (deg) of its proper similarity fit (Umeyama over the markers it found), and its
        stable pairs to the labelled tracks `anchors` (markers `anchor_marks`) kept (< 1 tolerance), broken
        (> 2) and whether it has any."""
        seg = self.markerset.segments[s]
        template, idx = seg.template_mm, self._seg_idx[s]
        got_all = sel >= 0  # (T, k)
        w = got_all.astype(np.float64)[:, :, None]
        n_got = got_all.sum(axis=1)
        dst = q[np.maximum(sel, 0)] * w  # (T, k, 3), zero where not found
        cs = (w * template[None]).sum(axis=1) / n_got[:, None]
        cd = dst.sum(axis=1) / n_got[:, None]
        a = (template[None] - cs[:, None, :]) * w
        r_all, sv = proper_rotation(np.einsum("tki,tkj->tij", a, dst - cd[:, None, :] * w))
        scale_all = sv.sum(axis=1) / np.maximum((a * a).sum(axis=(1, 2)), 1e-12)
        t_all = cd - scale_all[:, None] * np.einsum("tij,tj->ti", r_all, cs)
        fit_all = (
            scale_all[:, None, None] * np.einsum("tij,kj->tki", r_all, template) + t_all[:, None, :]
        ) * w - dst
        rms_all = np.sqrt((fit_all**2).sum(axis=(1, 2)) / n_got)
        up_all = np.degrees(
            np.arccos(np.clip(np.einsum("tij,j->ti", r_all, seg.up_local) @ self.up, -1.0, 1.0))
        )
        if anchor_marks.size:
            soft = self.soft[np.ix_(idx, anchor_marks)][None] & got_all[:, :, None]  # (T, k, A)
            expect, tol, _rigid = self._tolerance(idx, anchor_marks)
            dist = np.linalg.norm(q[np.maximum(sel, 0)][:, :, None, :] - anchors[None, None, :, :], axis=3)
            res = np.abs(dist - expect[None]) / tol[None]
            s_ok_all = (soft & (res < 1.0)).sum(axis=(1, 2))
            s_bad_all = (soft & (res > 2.0)).sum(axis=(1, 2))
            has_soft = soft.any(axis=(1, 2))
        else:
            s_ok_all = s_bad_all = np.zeros(sel.shape[0], dtype=np.int64)
            has_soft = np.zeros(sel.shape[0], dtype=bool)
        return scale_all, rms_all, up_all, s_ok_all, s_bad_all, has_soft

    def _seed_segment(
        self, s: int, q: FloatArray, anchor_marks: IntArray, anchors: FloatArray
    ) -> tuple[IntArray, float] | None:
        """The one hypothesis (track row per segment marker, -1 missing; scale) for segment `s` among the
        unlabelled tracks `q` (U, 3), or None when none fits or two fit alike. Labelled tracks (`anchors` (A, 3)
        of markers `anchor_marks`) confirm or refute a hypothesis through the stable pairs across segments."""
        c, seg = self.config, self.markerset.segments[s]
        template = seg.template_mm
        k = template.shape[0]
        lo, hi = self._scale_range()
        placed = self._placements(s, q, lo, hi)
        self._placed = placed is not None  # (read by `_seed`: a segment placed by no triangle)
        if placed is None:
            return None
        mappings, scales, close = placed
        three = k == 4 and len(self._seed_bases[s]) > 1
        # A 5+ marker segment may miss one marker, no more; a 4-marker one may when all its triangles were tried.
        need = k - 1 if k > 4 or three else k
        found = (mappings >= 0).sum(axis=1)
        # One marker short of `need`: a rival, never a winner (the same shape beside, one marker just outside).
        short = min(need - 1, 3) if k > 3 and c.rival_short else need
        # ... and only when a track lies near the marker missing: the shape nearly whole, not a stray triangle.
        whole = np.all((mappings >= 0) | close, axis=1)
        keep = ((found >= need) | ((found >= short) & whole)) & (scales >= lo) & (scales <= hi)
        use_up = bool(np.isfinite(seg.up_spread_deg) and seg.up_spread_deg < c.up_spread_deg)
        planar = self._planar[s]
        hyps: list[tuple[float, IntArray, float, bool]] = []
        strays: list[tuple[float, IntArray]] = []
        widest = list(self._bases[s])
        sel = mappings[keep]
        if not sel.size:
            return None
        scale_all, rms_all, up_all, s_ok_all, s_bad_all, has_soft = self._fit_placements(
            s, sel, q, anchor_marks, anchors
        )
        got_all, n_got = sel >= 0, (sel >= 0).sum(axis=1)
        for i, (mapping, near, nearly) in enumerate(zip(sel, close[keep], whole[keep], strict=True)):
            got = got_all[i]
            scale, rms = float(scale_all[i]), float(rms_all[i])
            if rms > c.rival_rms * c.fit_rms_mm * scale or not lo <= scale <= hi:
                continue
            # A fit just over the RMS bound is no winner, but still a rival: the same shape beside the winner
            # (a twin, a mirror) must not lose only by the noise of one frame.
            poor = rms > c.fit_rms_mm * scale or int(n_got[i]) < need
            # One of 4 missing: a triangle, which another triangle of the body may match (a hand, a foot): a
            # winner only confirmed by its labelled neighbours and with no free track near the marker missing;
            # unconfirmed, a rival only when a track lies near the marker missing (the old 4-of-4 rule).
            # ... and so is a larger segment found without a marker of its widest triangle (from its other
            # triangles, which meet more placements: the other leg, a ghost beside a hidden marker).
            extra = k > 4 and c.seed_any_missing and not bool(got[widest].all())
            short_four = (three and int(n_got[i]) < k) or extra
            poor = poor or (short_four and bool((near & ~got).any()))
            s_ok = s_bad = 0
            cost = rms / (c.fit_rms_mm * scale) + float(k - n_got[i])
            angle = 180.0
            if use_up and planar:
                angle = float(up_all[i])
                cost += angle / c.up_deg
            if has_soft[i]:
                s_ok, s_bad = int(s_ok_all[i]), int(s_bad_all[i])
                if s_bad > s_ok:
                    continue
                cost += s_bad + 0.5 * max(0, 2 - s_ok)
                poor = poor or c.seed_soft_ratio * s_bad > s_ok
            elif (planar if c.flat_needs_up else k == 3) and angle > c.up_deg:
                # Nothing to confirm a flat segment (a triangle, a head's four markers), whose mirror image fits
                # it as well turned over: its neighbours, or standing as it stood.
                continue
            if short_four and (s_ok < (c.extra_confirm if extra else 2) or s_bad > 0):
                if not nearly:
                    # A stray triangle (as when 4 of 4 are needed): no hypothesis, and a rival only of a winner on
                    # the same tracks (gait9's left foot: its 3 seen, unconfirmed, and the same tracks turned onto
                    # another of its triangles, confirmed by chance: neither).
                    strays.append((cost, mapping))
                    continue
                poor = True
            # Fits, but badly (hands held at the hips are not a pelvis): a rival still, never the winner.
            hyps.append((cost, mapping, scale, poor or cost > c.seed_max_cost))
        if not hyps:
            return None
        won = _unique_winner(hyps, c.margin, need, k if three else 0)  # (sorts `hyps`: the winner's first)
        return None if won is None or _stray_rival(won[0], k, strays, hyps[0][0] + c.margin) else won


def _transposed(base: IntArray, pairs: Sequence[tuple[int, int]]) -> IntArray:
    """(1 + P, k): the placement `base` (k,), then it with each pair (i, j) of `pairs` exchanged."""
    out = np.tile(base, (1 + len(pairs), 1))
    for t, (i, j) in enumerate(pairs, start=1):
        out[t, i], out[t, j] = base[j], base[i]
    return out


def _maps_agree(a: dict[int, int], b: dict[int, int]) -> bool:
    """Two marker → track maps place no marker on another track and no track as another marker."""
    tracks_a, tracks_b = {u: m for m, u in a.items()}, {u: m for m, u in b.items()}
    return all(a.get(m, u) == u for m, u in b.items()) and all(
        tracks_a.get(u, m) == m for u, m in tracks_b.items()
    )


def _deviation_mm(where: FloatArray, a: IntArray, b: IntArray, expect: FloatArray) -> FloatArray:
    """|distance − expected| of the pairs (a, b) of the positions `where` (M, 3): NaN where one end is unseen."""
    diff = where[a] - where[b]
    return np.asarray(np.abs(np.sqrt(np.einsum("ij,ij->i", diff, diff)) - expect))


def _median(x: FloatArray) -> float:
    """`np.median` of a small 1-D array (the same value), without its overhead."""
    v = np.sort(x)
    n = v.size
    return float(v[n // 2]) if n % 2 else float((v[n // 2 - 1] + v[n // 2]) / 2.0)


def _stray_rival(best: IntArray, k: int, strays: list[tuple[float, IntArray]], below: float) -> bool:
    """A short winner `best` (fewer than its segment's `k` markers found) meets every placement: True when one
    of `strays` (cost, mapping) costs under `below` and places the segment on some of `best`'s tracks otherwise
    (not a subset of it)."""
    if int((best >= 0).sum()) >= k:
        return False
    for cost, other in strays:
        shared = np.intersect1d(other[other >= 0], best[best >= 0]).size > 0
        if cost < below and shared and not bool(np.all((other == best) | (other < 0) | (best < 0))):
            return True
    return False


def _unique_winner(
    hyps: list[tuple[float, IntArray, float, bool]], margin: float, need: int, whole: int = 0
) -> tuple[IntArray, float] | None:
    """The least-cost hypothesis (cost, mapping, scale, poor) when no rival comes within `margin` of it and it
    is not `poor` (a rival only: a fit just over a bound, a marker short); else None (unlabelled, no guess).
    `whole` > 0: a winner with all `whole` markers found has, as a short rival, only a twin (other tracks), as
    when `need` is `whole`; a short winner meets every other placement."""
    hyps.sort(key=lambda h: h[0])
    best = hyps[0]
    twin_below = whole if whole and int((best[1] >= 0).sum()) >= whole else need
    for other in hyps[1:]:
        if other[0] >= best[0] + margin:
            break
        o, b = other[1], best[1]
        if int((o >= 0).sum()) < twin_below and np.intersect1d(o[o >= 0], b[b >= 0]).size:
            continue  # one marker short: a rival only as the same shape on other tracks (a twin)
        if not np.all((o == b) | (o < 0) | (b < 0)):  # a subset of the winner is no rival
            return None  # two hypotheses fit alike: leave the segment unlabelled
    return None if best[3] else (best[1], best[2])


def _predict(
    template: FloatArray,
    base: IntArray,
    q: FloatArray,
    triples: IntArray,
    gate_mm: float,
    ambiguous: float = 0.0,
) -> tuple[IntArray, FloatArray, NDArray[np.bool_]]:
    """For each base-triangle match (T, 3): the similarity fit of the template's base onto it (proper rotation,
    batched Kabsch–Umeyama), the track nearest each predicted marker within `gate_mm`·scale (one track per
    marker; -1 none), as mappings (T, k), the scales (T,), and where a track lies within 2 × the gate (T, k)."""
    if kernels.active():  # the same, compiled (its rotations LAPACK's to rounding)
        return kernels.label_predict(template, base, q, triples, (gate_mm, ambiguous))
    src = template[base]
    dst = q[triples]  # (T, 3, 3)
    cs, cd = src.mean(axis=0), dst.mean(axis=1)
    a, b = src - cs, dst - cd[:, None, :]
    r, sv = proper_rotation(np.einsum("ki,tkj->tij", a, b))
    scale = sv.sum(axis=1) / max(float((a * a).sum()), 1e-12)  # Umeyama's scale
    t = cd - scale[:, None] * np.einsum("tij,j->ti", r, cs)
    pred = scale[:, None, None] * np.einsum("kj,tij->tki", template, r) + t[:, None, :]  # (T, k, 3)
    dist = np.linalg.norm(pred[:, :, None, :] - q[None, None, :, :], axis=3)  # (T, k, U)
    near = np.argmin(dist, axis=2)
    nearest = np.take_along_axis(dist, near[..., None], axis=2)[..., 0]
    ok = nearest < gate_mm * scale[:, None]
    if ambiguous > 0 and dist.shape[2] > 1:
        # Two tracks near a predicted marker, the second not `ambiguous` × the gate further: neither (a torso
        # twisted from its learned shape predicts C7 between C7 and the back of the head).
        second = np.partition(dist, 1, axis=2)[..., 1]
        ok &= second >= nearest + ambiguous * gate_mm * scale[:, None]
    close = nearest < 2.0 * gate_mm * scale[:, None]  # a track near, if not inside the gate
    mapping = np.where(ok, near, -1).astype(np.int64)
    mapping[:, base] = triples
    # One track per marker: a track used twice in a placement is no match for either (its base markers kept).
    same = (mapping[:, :, None] == mapping[:, None, :]) & (mapping[:, :, None] >= 0)  # (T, k, k)
    same[:, np.arange(mapping.shape[1]), np.arange(mapping.shape[1])] = False
    dup = same.any(axis=2)
    dup[:, base] = False
    mapping[dup] = -1
    return mapping, scale, close


def _robust_fit(
    src: FloatArray, dst: FloatArray, rms_mm: float
) -> tuple[FloatArray, FloatArray, float, float] | None:
    """Similarity fit src → dst (K, 3), dropping the worst point while the RMS exceeds `rms_mm` and 4 or more
    remain: (R, t, scale, RMS), or None when no 3 points fit."""
    keep = np.arange(src.shape[0])
    while True:
        r, t, scale = kabsch(src[keep], dst[keep], scale=True)
        err = np.linalg.norm(scale * src[keep] @ r.T + t - dst[keep], axis=1)
        rms = float(np.sqrt(np.mean(err**2)))
        if rms <= rms_mm:
            return r, t, scale, rms
        if keep.size <= 3:
            return None
        keep = np.delete(keep, int(np.argmax(err)))


def _plausible(
    res: FloatArray, hard: NDArray[np.bool_], soft: NDArray[np.bool_], gate: float
) -> NDArray[np.bool_]:
    """Label × track pairs (L, U) whose normalised residuals `res` (L, U, A) to the anchors agree: no segment
    pair broken, no more stable pairs broken than kept, and 2 agreeing pairs of which one inside the segment
    (or 3 stable pairs); `gate` scales what agreeing (< gate) and broken (> 2·gate) mean."""
    near, far = res < gate, res > 2.0 * gate
    h_ok, h_bad = (hard & near).sum(axis=2), (hard & far).sum(axis=2)
    s_ok, s_bad = (soft & near).sum(axis=2), (soft & far).sum(axis=2)
    return np.asarray((h_bad == 0) & (s_bad <= s_ok) & (((h_ok >= 1) & (h_ok + s_ok >= 2)) | (s_ok >= 3)))


def _dominant(
    ok: NDArray[np.bool_], loose: NDArray[np.bool_], cost: FloatArray, margin: float
) -> NDArray[np.bool_]:
    """Grow's label × track pairs (L, U) that fit at the gate and whose every rival at the looser gate (another
    track for the label, another label for the track) fits at the gate neither and costs `margin` × as much plus
    2 (`cost` (L, U): Σ min(z, 3)² over the pairs to the labelled tracks): `RUPA` agreeing with 15 stable pairs
    is not held back by `RTHI`, which breaks 3 of its 8 on that track but keeps 4 at the looser gate."""
    bound = margin * cost + 2.0  # (L, U): what a rival must cost
    # A rival's cost; one that fits at the gate is never outweighed (-inf); no rival (not loose): +inf.
    rival = np.where(loose, np.where(ok, -np.inf, cost), np.inf)
    out = np.zeros(ok.shape, dtype=bool)
    for li, ui in np.argwhere(ok).tolist():
        least = min(
            float(np.delete(rival[li], ui).min(initial=np.inf)),
            float(np.delete(rival[:, ui], li).min(initial=np.inf)),
        )
        out[li, ui] = least >= bound[li, ui]
    return out


def _closed_pairs(
    ok: NDArray[np.bool_],
    loose: NDArray[np.bool_],
    per_label: IntArray,
    per_track: IntArray,
    cost: FloatArray,
    margin: float,
) -> NDArray[np.bool_]:
    """Grow's two labels × two tracks that no other label or track comes near at the looser gate (a wrist's
    two markers, 145 mm apart, each plausible for the other's track: their learned distances to the forearm
    differ by 25 mm, about one tolerance): one pairing taken (L, U) when it fits both ways at the gate and the
    crossed pairing is no pairing at the looser gate or costs (Σ min(z, 3)² over their pairs to the labelled
    tracks) `margin` × as much plus 2 (as `_best_pair`); else none of them."""
    take = np.zeros(ok.shape, dtype=bool)
    for li in np.flatnonzero((per_label >= 1) & (per_label <= 2)).tolist():
        tracks = np.flatnonzero(loose[li])
        labels = np.flatnonzero(loose[:, tracks].any(axis=1))
        if labels.size != 2 or tracks.size > 2 or li != int(labels[0]):
            continue  # each block once, from its lower label
        tracks = np.flatnonzero(loose[labels].any(axis=0))
        if tracks.size != 2 or (per_track[tracks] > 2).any() or (per_label[labels] > 2).any():
            continue  # not closed: another track or label comes near
        (l1, l2), (u1, u2) = labels.tolist(), tracks.tolist()
        straight = bool(loose[l1, u1] and loose[l2, u2])
        crossed = bool(loose[l1, u2] and loose[l2, u1])
        for (a, b), other, rival in (((u1, u2), crossed, (u2, u1)), ((u2, u1), straight, (u1, u2))):
            if not (ok[l1, a] and ok[l2, b]):
                continue
            worse = float(cost[l1, rival[0]] + cost[l2, rival[1]])
            if not other or worse >= margin * float(cost[l1, a] + cost[l2, b]) + 2.0:
                take[l1, a] = take[l2, b] = True
    return take


def _symmetries(d_mm: FloatArray, tol_mm: float) -> list[IntArray]:
    """The permutations (not the identity) of a segment's 3 to 6 markers that keep every distance between them
    (`d_mm` (k, k)) within `tol_mm`, each as the marker position each position takes."""
    k = d_mm.shape[0]
    if not 3 <= k <= 6:
        return []
    out = []
    for perm in itertools.permutations(range(k)):
        q = np.array(perm, dtype=np.int64)
        if perm != tuple(range(k)) and np.all(np.abs(d_mm[np.ix_(q, q)] - d_mm) <= tol_mm):
            out.append(q)
    return out


def _widest_triangle(template: FloatArray) -> tuple[int, int, int]:
    """The three template markers spanning the largest triangle (the best-conditioned seed)."""
    k = template.shape[0]
    best, area = (0, min(1, k - 1), min(2, k - 1)), -1.0
    for a in range(k):
        for b in range(a + 1, k):
            for c in range(b + 1, k):
                x = 0.5 * float(
                    np.linalg.norm(np.cross(template[b] - template[a], template[c] - template[a]))
                )
                if x > area:
                    best, area = (a, b, c), x
    return best


def _triangle_area(template: FloatArray, tri: tuple[int, int, int]) -> float:
    a, b, c = template[list(tri)]
    return 0.5 * float(np.linalg.norm(np.cross(b - a, c - a)))


def _widest_without_each(template: FloatArray, least: float) -> list[tuple[int, int, int]]:
    """For each marker of `template` (K, 3), the widest triangle of the others when it spans `least` × the
    widest triangle's area or more (a thin one, along a shank, fits its mirror image as well); each once, the
    widest first."""
    k = template.shape[0]
    widest = _widest_triangle(template)
    out: list[tuple[int, int, int]] = [widest]
    bound = least * _triangle_area(template, widest)
    for j in range(k):
        rest = np.array([i for i in range(k) if i != j])
        a, b, c = (int(rest[i]) for i in _widest_triangle(template[rest]))
        if (a, b, c) not in out and _triangle_area(template, (a, b, c)) >= bound:
            out.append((a, b, c))
    return out


def _all_triangles(k: int) -> list[tuple[int, int, int]]:
    """Every triangle (a < b < c) of `k` markers."""
    return [(a, b, c) for a in range(k) for b in range(a + 1, k) for c in range(b + 1, k)]


def _triangle_matches(
    template: FloatArray, base: tuple[int, int, int], dist: FloatArray, tol_mm: float, lo: float, hi: float
) -> IntArray:
    """Track triples (T, 3), in (a, b, c) order, whose distances (`dist` (U, U) between the tracks) match the
    template's base triangle up to one scale in [lo, hi] (the triangle's mean side ratio; each side within the
    shape tolerance of it, so a subject near a bound is not lost to one side's noise)."""
    a, b, e = base
    d1 = float(np.linalg.norm(template[a] - template[b]))
    d2 = float(np.linalg.norm(template[b] - template[e]))
    d3 = float(np.linalg.norm(template[e] - template[a]))
    eps = tol_mm / np.array([d1, d2, d3])  # shape tolerance: tol_mm on each side
    r1, r2, r3 = dist / d1, dist / d2, dist / d3
    m1 = (r1 >= lo - eps[0]) & (r1 <= hi + eps[0])
    m2 = (r2 >= lo - eps[1]) & (r2 <= hi + eps[1])
    m3 = (r3 >= lo - eps[2]) & (r3 <= hi + eps[2])
    # The pairs (a, b) matching the first side, then the c closing each (sparse: not the (U, U, U) cube).
    ia, ib = np.nonzero(m1)
    pi, ic = np.nonzero(m2[ib] & m3.T[ia])
    if pi.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    ia, ib = ia[pi], ib[pi]
    x1, x2, x3 = r1[ia, ib], r2[ib, ic], r3[ic, ia]
    mean = (x1 + x2 + x3) / 3.0
    keep = (np.abs(x1 - mean) < eps[0]) & (np.abs(x2 - mean) < eps[1]) & (np.abs(x3 - mean) < eps[2])
    keep &= (mean >= lo) & (mean <= hi)
    return np.stack([ia[keep], ib[keep], ic[keep]], axis=1).astype(np.int64)


class _Tracker(Protocol):
    def step(self, blobs: Sequence[Blobs2D], frame_index: int, t_ns: int) -> FusedFrame: ...

    @property
    def last_local_tracks(self) -> list[LocalTracks]: ...

    def reset(self) -> None: ...


class LabelledTracker:
    """A tracker whose fused frames come out labelled by `labeller` (the live pipeline's `Fuser`)."""

    def __init__(self, tracker: _Tracker, labeller: Labeller) -> None:
        self.tracker = tracker
        self.labeller = labeller

    def step(self, blobs: Sequence[Blobs2D], frame_index: int, t_ns: int) -> FusedFrame:
        return self.labeller.step(self.tracker.step(blobs, frame_index, t_ns))

    @property
    def last_local_tracks(self) -> list[LocalTracks]:
        return self.tracker.last_local_tracks

    def reset(self) -> None:
        self.tracker.reset()
        self.labeller.reset()


# --- scoring -----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LabelScore:
    """Shares of fused samples matched to a truth marker (within the gate) that carry its label, another label
    or none; `ghost_labelled` samples matched to no truth yet labelled; `wrong_runs_over_5` runs of more than 5
    frames in which one ID held a wrong label; `longest_wrong_run` frames."""

    samples: int
    correct: float
    wrong: float
    unlabelled: float
    ghost_labelled: int
    wrong_runs_over_5: int
    longest_wrong_run: int

    def table(self) -> str:
        return (
            f"labels: {self.samples} fused samples matched to truth: correct {100 * self.correct:.2f} %, "
            f"wrong {100 * self.wrong:.3f} %, unlabelled {100 * self.unlabelled:.2f} %; "
            f"labelled ghosts {self.ghost_labelled}; wrong labels held > 5 frames: {self.wrong_runs_over_5} "
            f"(longest {self.longest_wrong_run})"
        )


def _until_first_jump(truth_mm: FloatArray, first_frame: int, jump_mm: float) -> FloatArray:
    """Truth (F, M, 3) with each marker made a gap from its first one-frame step over `jump_mm` after
    `first_frame` on."""
    out = np.array(truth_mm, dtype=np.float64)
    step = np.linalg.norm(np.diff(out[first_frame:], axis=0), axis=2)  # (F - first - 1, M), NaN across gaps
    for m in np.flatnonzero(np.any(step > jump_mm, axis=0)).tolist():
        out[first_frame + 1 + int(np.argmax(step[:, m] > jump_mm)) :, m] = np.nan
    return out


def score_labels(
    frames: Iterable[FusedFrame],
    truth_mm: FloatArray,
    truth_labels: tuple[str, ...] | list[str],
    gate_mm: float = 30.0,
    first_frame: int = 0,
    cut_jumps_mm: float = 0.0,
) -> LabelScore:
    """Score the labels of fused frames against truth (F, M, 3) mm (frame index = truth row) named
    `truth_labels`: each measured fused sample is matched to the nearest truth marker within `gate_mm` (one
    sample per truth marker, Hungarian). Frames before `first_frame` are not scored. `cut_jumps_mm` > 0: a truth
    label is scored only up to its first one-frame step over this from `first_frame` on (a vendor's label moved
    to another physical marker there, so it no longer names the marker it named before)."""
    from scipy.optimize import linear_sum_assignment

    names = [str(s) for s in truth_labels]
    if cut_jumps_mm > 0:
        truth_mm = _until_first_jump(truth_mm, max(first_frame, 0), cut_jumps_mm)
    correct = wrong = unlabelled = ghosts = 0
    run: dict[int, int] = {}
    runs_over, longest = 0, 0
    for f in frames:
        if f.frame_index < first_frame or not 0 <= f.frame_index < truth_mm.shape[0]:
            continue
        truth = truth_mm[f.frame_index]
        seen = np.flatnonzero(np.all(np.isfinite(truth), axis=1))
        p = np.asarray(f.p_mm, dtype=np.float64)
        rows = np.flatnonzero(np.all(np.isfinite(p), axis=1) & (f.marker_class != MarkerClass.PREDICTED))
        match = np.full(len(f), -1, dtype=np.int64)
        if rows.size and seen.size:
            dist = np.linalg.norm(p[rows][:, None, :] - truth[seen][None, :, :], axis=2)
            ri, ci = linear_sum_assignment(np.where(dist < gate_mm, dist, 1e6))
            ok = dist[ri, ci] < gate_mm
            match[rows[ri[ok]]] = seen[ci[ok]]
        wrong_now: set[int] = set()
        for r in rows.tolist():
            lab = f.labels[r] if r < len(f.labels) else ""
            is_label = lab in names
            if match[r] < 0:
                ghosts += int(is_label)
            elif not is_label:
                unlabelled += 1
            elif lab == names[match[r]]:
                correct += 1
            else:
                wrong += 1
                wrong_now.add(int(f.ids[r]))
        for i in list(run):
            if i not in wrong_now:
                runs_over += int(run[i] > 5)
                del run[i]
        for i in wrong_now:
            run[i] = run.get(i, 0) + 1
            longest = max(longest, run[i])
    runs_over += sum(1 for n in run.values() if n > 5)
    total = max(correct + wrong + unlabelled, 1)
    return LabelScore(
        correct + wrong + unlabelled,
        correct / total,
        wrong / total,
        unlabelled / total,
        ghosts,
        runs_over,
        longest,
    )
