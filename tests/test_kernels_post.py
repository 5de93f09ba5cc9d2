"""The compiled kernels of the post-fusion stages (`mvcap.kernels`: rigid bodies, marker-set labelling) give what
their NumPy references give: the same labels to the bit, the same body poses within rounding (1e-9 mm), through
occlusions, new IDs, swapped IDs, ghosts and bodies found again from 3 markers."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from appliance.offline import scene_body_definitions
from fusion import labeling
from fusion.labeling import Labeller
from fusion.markerset import MarkerSet, learn_markerset
from fusion.rigid import RigidBodyTracker
from mvcap import kernels
from mvcap.messages import FusedFrame, MarkerClass, RigidBodyPose
from mvcap.world import get_scene
from tests.test_labeling import fused_frames

pytestmark = pytest.mark.skipif(kernels.backend() != "numba", reason="numba backend not available")

CMU = Path(__file__).parent / "data" / "c3d" / "85_02.c3d"
LEARN_FRAMES = 240


@pytest.fixture(scope="module", autouse=True)
def _warm() -> None:
    kernels.warm_up()


@pytest.fixture(scope="module")
def cmu_set() -> MarkerSet:
    scene = get_scene(f"c3d:{CMU}")
    return learn_markerset(scene.positions_mm[:LEARN_FRAMES], scene.labels, name="cmu41")


def _fused(frame: int, p_mm: np.ndarray, ids: np.ndarray) -> FusedFrame:
    n = p_mm.shape[0]
    z = np.zeros((n, 3))
    cls = np.full(n, MarkerClass.SUBSYSTEM, dtype=np.int8)
    return FusedFrame(frame, ids, (), p_mm, z, z, z, cls, np.ones(n, dtype=np.int16))


def test_labels_and_segment_scales_are_the_references_to_the_bit(cmu_set: MarkerSet) -> None:
    scene = get_scene(f"subject:{CMU}?scale=1.1&start=300")  # a new subject: seeds, scales, swaps, strikes
    frames = fused_frames(scene.positions_mm[:260], swap=True)

    def run() -> tuple[list[tuple[str, ...]], list[np.ndarray]]:
        labeller = Labeller(cmu_set)
        labels, scales = [], []
        for f in frames:
            labels.append(labeller.step(f).labels)
            scales.append(labeller.seg_scale.copy())
        return labels, scales

    with kernels.use("numpy"):
        ref = run()
    out = run()
    assert sum(lab in cmu_set.markers for lab in ref[0][-1]) >= 35  # the subject is labelled
    assert out[0] == ref[0]
    for r, o in zip(ref[1], out[1], strict=True):
        np.testing.assert_array_equal(o, r)


def test_check_counts_and_swap_costs_are_the_references_to_the_bit(cmu_set: MarkerSet) -> None:
    scene = get_scene(f"c3d:{CMU}")
    labeller = Labeller(cmu_set)
    rng = np.random.default_rng(4)
    m = len(cmu_set.markers)
    for f in range(LEARN_FRAMES, LEARN_FRAMES + 200, 5):
        where = scene.positions_mm[f] + rng.normal(0.0, 2.0, (m, 3))
        where[rng.random(m) < 0.15] = np.nan  # markers not labelled now
        where[rng.integers(m)] += rng.normal(0.0, 40.0, 3)  # one far off: broken pairs
        strikes = rng.integers(0, 3, m)
        labeller._strikes = strikes.copy()
        h_ref = labeller._check_counts(where)
        strikes_out = strikes.copy()
        edges = (
            labeller._edge_a,
            labeller._edge_b,
            labeller._edge_hard,
            labeller._edge_expect,
            labeller._edge_gate,
        )
        h_out = kernels.label_check(where, edges, strikes_out, 3)
        np.testing.assert_array_equal(h_out, h_ref)
        np.testing.assert_array_equal(strikes_out, labeller._strikes)
        seen = np.flatnonzero(np.all(np.isfinite(where), axis=1))
        a, cand = int(seen[0]), seen[1:]
        with kernels.use("numpy"):
            now_ref, swapped_ref = labeller._pair_costs(a, cand, where)
        now, swapped = kernels.pair_costs(a, cand, where, (labeller._expect, labeller._tol, labeller.rigid))
        np.testing.assert_array_equal(now, now_ref)  # the same sums, to the bit
        np.testing.assert_array_equal(swapped, swapped_ref)
        assert labeller._symmetries  # the head and the pelvis: left and right exchanged keep their shapes
        for symmetry in labeller._symmetries:
            got = kernels.turn_costs(where, symmetry, (labeller._expect, labeller._tol))
            assert got == labeller._turn_costs(where, symmetry)


def test_swaps_tables_and_scales_are_the_references_to_the_bit(cmu_set: MarkerSet) -> None:
    """`_swap`'s loop, `_refresh`'s tables and `_update_scales`' medians, compiled (`label_swaps`,
    `label_tables`, `label_scales`) and in NumPy, on the same labels: two tracks swapped are exchanged back,
    the same pairs in the same order, and the tables and scales agree to the bit."""
    scene = get_scene(f"c3d:{CMU}")
    rng = np.random.default_rng(7)
    m = len(cmu_set.markers)
    ids = np.arange(m, dtype=np.int64)
    near = Labeller(cmu_set)._swap_near & ~np.eye(m, dtype=bool)
    exchanged = 0
    for f in range(LEARN_FRAMES, LEARN_FRAMES + 200, 10):
        p = scene.positions_mm[f] * rng.uniform(0.9, 1.1) + rng.normal(0.0, 1.0, (m, 3))
        known = rng.random(len(cmu_set.segments)) < 0.5  # some segments' scales known
        a = int(rng.integers(m))  # the tracker swapped two tracks of neighbouring markers
        b = int(rng.choice(np.flatnonzero(near[a])))
        results = []
        for backend in ("numpy", "numba"):
            with kernels.use(backend):
                labeller = Labeller(cmu_set)
                labeller.seg_scale[known] = 1.05
                labeller._refresh()
                for i in range(m):
                    labeller._assign(int(ids[i]), i)
                marks = np.arange(m)
                where = labeller._where(marks, p)
                where[[a, b]] = where[[b, a]]
                bad = np.flatnonzero(labeller._check_counts(where))
                before = dict(labeller.label_of)
                labeller._swap(marks, where, bad)
                swaps = {k: v for k, v in labeller.label_of.items() if before[k] != v}
                labeller._update_scales(marks, where)
                results.append((swaps, where, labeller.seg_scale, labeller._expect, labeller._tol,
                                labeller._edge_gate))  # fmt: skip
        (swaps_ref, *ref), (swaps, *out) = results
        assert swaps == swaps_ref
        exchanged += bool(swaps)
        for r, o in zip(ref, out, strict=True):
            np.testing.assert_array_equal(o, r)
    assert exchanged >= 15  # most of the swapped pairs are told apart and exchanged back


def test_segment_placements_are_the_references() -> None:
    """`_predict` compiled (`kernels.label_predict`) and in NumPy on random segments and tracks, a true placement
    among them: the same track for every marker of every placement (ambiguity rule on and off), the same
    tracks near, and the scales within rounding (the rotations by Jacobi, not LAPACK)."""
    rng = np.random.default_rng(1)
    placed = 0
    for _ in range(200):
        k = int(rng.integers(3, 7))
        template = rng.normal(0.0, 100.0, (k, 3))
        base = np.sort(rng.choice(k, 3, replace=False)).astype(np.int64)
        q = rng.normal(0.0, 300.0, (int(rng.integers(k, 30)), 3))
        rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        rot *= np.sign(np.linalg.det(rot))
        q[:k] = (
            rng.uniform(0.8, 1.25) * template @ rot.T
            + rng.normal(0.0, 300.0, 3)
            + rng.normal(0.0, 2.0, (k, 3))
        )
        triples = np.array(
            [rng.choice(q.shape[0], 3, replace=False) for _ in range(int(rng.integers(1, 40)))]
        )
        triples[0] = base  # the true placement's base
        for ambiguous in (0.0, 0.5):
            with kernels.use("numpy"):
                ref = labeling._predict(template, base, q, triples, 8.0, ambiguous)
            out = labeling._predict(template, base, q, triples, 8.0, ambiguous)
            np.testing.assert_array_equal(out[0], ref[0])
            np.testing.assert_array_equal(out[2], ref[2])
            np.testing.assert_allclose(out[1], ref[1], rtol=1e-12)
            placed += int((ref[0][0] >= 0).all())
    assert placed >= 250  # most true placements are found whole (302 of the 400)


def _poses(scene_name: str, frames: range, seed: int) -> tuple[list[tuple[RigidBodyPose, ...]], int]:
    """Every frame's poses, and how many frame sets the compiled whole-set step (`kernels.rigid_track`) did."""
    scene = get_scene(scene_name)
    rng = np.random.default_rng(seed)
    clutter = rng.uniform([-1200, -1200, 0], [1200, 1200, 1800], (25, 3))
    tracker = RigidBodyTracker(scene_body_definitions(scene), scene.rate_hz)
    out = []
    for f in frames:
        p = scene.positions_mm[f]
        p = p[np.isfinite(p).all(axis=1)]
        p = np.concatenate([p + rng.normal(0.0, 0.15, p.shape), clutter])
        frame = _fused(f, p, rng.permutation(p.shape[0]).astype(np.int64))
        # the cameras' agreement on each marker: a marker now and then 10× worse (its blobs merged in a view)
        residual_px = np.where(rng.random(p.shape[0]) < 0.05, 0.3, 0.03)
        out.append(tracker.step(replace(frame, residual_px=residual_px), round(f / scene.rate_hz * 1e9)))
    return out, tracker.compiled_steps


@pytest.mark.parametrize(("scene_name", "frames"), [("drone", range(500, 1500)), ("twins", range(900, 1200))])
def test_body_poses_are_the_references_within_rounding(scene_name: str, frames: range) -> None:
    """The drone take holds a full occlusion, a return on 3 markers, a missing marker and a ghost next to it;
    the twins cross after an occlusion."""
    with kernels.use("numpy"):
        ref, none = _poses(scene_name, frames, 1)
    out, whole = _poses(scene_name, frames, 1)
    # the usual frame set in one compiled call (`kernels.rigid_track`), its weighted refits too
    assert none == 0 and whole > 0.5 * len(frames)
    measured = 0
    for r_set, o_set in zip(ref, out, strict=True):
        for r, o in zip(r_set, o_set, strict=True):
            assert (o.status, o.marker_ids.tolist(), o.body_markers.tolist()) == (
                r.status, r.marker_ids.tolist(), r.body_markers.tolist()
            )  # fmt: skip
            np.testing.assert_allclose(o.p_mm, r.p_mm, rtol=0, atol=1e-9, equal_nan=True)
            np.testing.assert_allclose(o.q_xyzw, r.q_xyzw, rtol=0, atol=1e-12, equal_nan=True)
            np.testing.assert_allclose(o.v_mm_s, r.v_mm_s, rtol=0, atol=1e-6, equal_nan=True)
            np.testing.assert_allclose(o.w_rad_s, r.w_rad_s, rtol=0, atol=1e-9, equal_nan=True)
            measured += r.measured
    assert measured > 0.8 * len(frames)


def test_the_compiled_gate_is_the_reference_on_a_tracked_body() -> None:
    scene = get_scene("drone")
    tracker = RigidBodyTracker(scene_body_definitions(scene), scene.rate_hz)
    for f in range(100, 110):
        p = scene.positions_mm[f]
        tracker.step(
            _fused(f, p[np.isfinite(p).all(axis=1)], np.arange(4, dtype=np.int64)), round(f / 120 * 1e9)
        )
    track = tracker._store.track(0)
    assert track is not None
    p = scene.positions_mm[110]
    points = p[np.isfinite(p).all(axis=1)] + np.random.default_rng(0).normal(0.0, 0.2, (4, 3))
    idx = np.zeros(1, dtype=np.int64)
    state = (np.array([track.p]), np.array([track.r]))
    speed = (np.array([track.v]), np.array([track.w]))
    dt, gate = np.full(1, 1 / 120), np.full(1, 10.0)
    ref = tracker._gate_reference(idx, points, state, speed, dt, gate, 0.5)
    bt = tracker._batch
    out = kernels.rigid_gate(
        points,
        (bt.far, bt.centred, bt.centroid, bt.centred_sq, bt.n_markers),
        (*state, *speed),
        dt,
        gate,
        0.5,
    )
    assert bool(out.good[0]) and bool(ref[0][0])
    np.testing.assert_array_equal(out.nearest, ref[1])
    for o, r in zip(out[2:], ref[2:], strict=True):
        np.testing.assert_allclose(o, r, rtol=0, atol=1e-9)


def test_the_compiled_kabsch_rotation_is_lapacks_on_planar_reflected_and_thin_bodies() -> None:
    """The whole-set step's SVD (one-sided Jacobi, `_numba_post._proper_rotation`) gives the rotation and cross
    term of `mvcap.geometry.proper_rotation` (LAPACK), on 4-marker bodies flat, mirrored or long and thin."""
    from mvcap.geometry import proper_rotation
    from mvcap.kernels import _numba_post

    rng = np.random.default_rng(7)
    for i in range(600):
        body = rng.normal(0.0, 60.0, (4, 3)) * [1.0, 1.0, (1.0, 0.0, 1e-6, 1.0)[i % 4]]
        body *= [1.0, (1.0, 1.0, 1.0, 0.1)[i % 4], 1.0]  # the last kind: thin
        body -= body.mean(axis=0)
        r_true, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        fused = body @ r_true.T + rng.normal(0.0, 0.2, (4, 3)) + rng.normal(0.0, 1500.0, 3)
        h = body.T @ fused  # uncentred, as the tracker forms it
        r_ref, sv = proper_rotation(h)
        r = np.empty((3, 3))
        cross = _numba_post._proper_rotation(h, r)
        np.testing.assert_allclose(r, r_ref, rtol=0, atol=1e-11)
        np.testing.assert_allclose(r @ r.T, np.eye(3), rtol=0, atol=1e-14)
        assert np.linalg.det(r) > 0
        assert abs(cross - sv.sum()) <= 1e-14 * abs(sv).sum()


def test_bodies_of_different_sizes_are_the_references_whole_set_step_included() -> None:
    """A 4-marker and a 6-marker body (the batch padded to 6), 25 clutter markers and a marker now and then
    missing: the same poses, marker IDs and body markers as the NumPy reference, most sets in one call."""
    from fusion.rigid import define_body
    from mvcap.world.bodies import DRONE_MM

    wand = np.vstack([DRONE_MM * 1.5, [[40.0, 95.0, 30.0], [-70.0, -20.0, 55.0]]])
    defs = [define_body("drone", DRONE_MM), define_body("wand", wand)]
    rng = np.random.default_rng(3)
    clutter = rng.uniform([-1200, -1200, 0], [1200, 1200, 1800], (25, 3))

    def run() -> tuple[list[tuple[RigidBodyPose, ...]], int]:
        noise = np.random.default_rng(11)
        tracker = RigidBodyTracker(defs, 120.0)
        out = []
        for f in range(300):
            turn = 0.01 * f
            rot = np.array(
                [[np.cos(turn), -np.sin(turn), 0.0], [np.sin(turn), np.cos(turn), 0.0], [0, 0, 1.0]]
            )
            drone = defs[0].markers_mm @ rot.T + [3.0 * f, 0.0, 1000.0]
            wand_at = defs[1].markers_mm @ rot + [-500.0, 2.0 * f, 1300.0]
            if f % 37 == 5:
                wand_at = wand_at[1:]  # a marker of the wand hidden this frame
            p = np.vstack([drone, wand_at, clutter])
            p = p + noise.normal(0.0, 0.15, p.shape)
            order = noise.permutation(p.shape[0])
            out.append(tracker.step(_fused(f, p[order], order.astype(np.int64)), round(f / 120 * 1e9)))
        return out, tracker.compiled_steps

    with kernels.use("numpy"):
        ref, _ = run()
    out, whole = run()
    assert whole > 250
    for r_set, o_set in zip(ref, out, strict=True):
        for r, o in zip(r_set, o_set, strict=True):
            assert r.measured
            assert (o.status, o.marker_ids.tolist(), o.body_markers.tolist()) == (
                r.status, r.marker_ids.tolist(), r.body_markers.tolist()
            )  # fmt: skip
            np.testing.assert_allclose(o.p_mm, r.p_mm, rtol=0, atol=1e-9)
            np.testing.assert_allclose(o.q_xyzw, r.q_xyzw, rtol=0, atol=1e-12)
            np.testing.assert_allclose(o.v_mm_s, r.v_mm_s, rtol=0, atol=1e-6)
            np.testing.assert_allclose(o.w_rad_s, r.w_rad_s, rtol=0, atol=1e-9)
