"""The paper mode against the paper's own numbers (Tables I and II) and its gates, through the real code."""

from __future__ import annotations

import warnings

import numpy as np

from fusion.filter import AlphaBetaFilter, FilterConfig
from fusion.modes import get_mode, mode_names
from fusion.paper import PaperFusion
from fusion.subsystem import GHOST_ID, Subsystem, epipolar_distance_px
from mvcap.messages import Blobs2D, Feedback, LocalTracks, MarkerClass, TrackState
from mvcap.presets import make_preset

TABLE_I = [
    (528.385, -232.728, 358.509),
    (522.454, -222.163, 349.096),
    (536.571, -231.568, 342.852),
    (535.798, -226.015, 342.539),
]


def _local(sub: int, p: tuple[float, float, float], gid: int, frame: int, lid: int = 0) -> LocalTracks:
    return LocalTracks(
        subsystem_id=sub,
        cameras=(2 * sub, 2 * sub + 1),
        frame_index=frame,
        t_ns=0,
        local_id=np.array([lid]),
        global_id=np.array([gid]),
        state=np.array([[1, 1]], dtype=np.int8),
        uv_px=np.full((1, 2, 2), np.nan),
        p_mm=np.array([p], dtype=float),
        residual_mm=np.array([0.5]),
    )


def test_table_1_fused_position_is_the_uniform_mean_of_four_subsystems() -> None:
    fusion = get_mode("paper", rig=make_preset("paper"), labels=["d12"], rate_hz=30.0)
    frame, feedback = fusion.fuse([_local(i, p, -1, 0) for i, p in enumerate(TABLE_I)], 0, 0)
    np.testing.assert_allclose(frame.p_mm[0], (530.802, -228.119, 348.249), atol=1e-3)
    assert [int(fb.global_id[0]) for fb in feedback] == [0, 0, 0, 0]
    # Next frame the subsystems carry the fed-back ID: class 1, the same Eq. (11) mean.
    frame, _ = fusion.fuse([_local(i, p, 0, 1) for i, p in enumerate(TABLE_I)], 1, 0)
    assert frame.marker_class[0] == MarkerClass.SUBSYSTEM
    assert frame.n_sources[0] == 4
    np.testing.assert_allclose(frame.p_mm[0], (530.802, -228.119, 348.249), atol=1e-3)


def test_table_2_error_is_fused_minus_predicted() -> None:
    f = AlphaBetaFilter(1, FilterConfig(rate_hz=30.0))
    f.update(np.array([[553.342, -357.69, 412.559]]), np.array([True]))
    f.update(np.array([[553.342, -357.69, 412.559]]), np.array([True]))  # at rest: prediction = position
    np.testing.assert_allclose(f.predict()[0], (553.342, -357.69, 412.559))
    err = f.update(np.array([[552.661, -354.104, 400.122]]), np.array([True]))
    np.testing.assert_allclose(err[0], (0.68121, 3.5864, 12.4366), atol=1e-3)


def test_prediction_follows_constant_velocity_and_error_grows_while_unmeasured() -> None:
    f = AlphaBetaFilter(1, FilterConfig(alpha=1.0, beta=1.0, rate_hz=10.0, predict_acceleration=False))
    for k in range(3):
        f.predict()
        f.update(np.array([[10.0 * k, 0.0, 0.0]]), np.array([True]))
    np.testing.assert_allclose(f.predict()[0], (30.0, 0.0, 0.0))  # Eq. (2): 100 mm/s × 0.1 s
    f.dv[:] = 5.0
    f.update(np.full((1, 3), np.nan), np.array([False]))  # class 3: the prediction stands in
    np.testing.assert_allclose(f.p[0], (30.0, 0.0, 0.0))
    before = f.dp.copy()
    f.predict()
    f.update(np.full((1, 3), np.nan), np.array([False]))
    assert np.all(f.dp > before)  # Eq. (3)


def test_eps2_widens_with_the_predictive_error() -> None:
    fusion = PaperFusion(make_preset("paper"), ["m"], rate_hz=30.0)
    for k in range(4):
        fusion.fuse([_local(0, (0.0, 0.0, 1000.0 + k), -1 if k == 0 else 0, k)], k, 0)
    fusion.filter.predict()
    small = fusion.eps2_mm()[0]
    fusion.filter.dp_hat[:] = 10.0
    assert fusion.eps2_mm()[0] == min(12.5 + 3.0 * np.sqrt(300.0), 150.0) > small


def test_known_n_turns_unclaimed_new_tracks_into_ghosts() -> None:
    fusion = PaperFusion(make_preset("paper"), ["m"], rate_hz=30.0)
    fusion.fuse([_local(0, (0.0, 0.0, 1000.0), -1, 0), _local(1, (1.0, 0.0, 1000.0), -1, 0)], 0, 0)
    tracks = [_local(0, (0.0, 0.0, 1000.0), 0, 1), _local(1, (500.0, 0.0, 1000.0), -1, 1, lid=7)]
    frame, feedback = fusion.fuse(tracks, 1, 0)
    assert frame.marker_class[0] == MarkerClass.SUBSYSTEM
    np.testing.assert_allclose(frame.p_mm[0], (0.0, 0.0, 1000.0))
    assert int(feedback[1].global_id[0]) == GHOST_ID


def test_registry_lists_paper() -> None:
    assert "paper" in mode_names()


def _seen(
    rig_p: object, sub: int, x: np.ndarray, state: tuple[int, int], gid: int, frame: int
) -> LocalTracks:
    """A subsystem's local track of the point x (3,), with the true 2D in every camera whose state is not 0."""
    from mvcap.geometry import Rig

    assert isinstance(rig_p, Rig)
    cams = rig_p.pairs[sub]
    uv = np.stack([rig_p.cameras[c].project(x[None])[0] for c in cams])
    uv[[s == 0 for s in state]] = np.nan
    both = all(s in (1, 3) for s in state)
    return LocalTracks(
        subsystem_id=sub,
        cameras=cams,
        frame_index=frame,
        t_ns=0,
        local_id=np.array([frame if gid < 0 else 0]),
        global_id=np.array([gid]),
        state=np.array([state], dtype=np.int8),
        uv_px=uv[None],
        p_mm=(x if both else np.full(3, np.nan))[None].astype(float),
        residual_mm=np.array([0.5 if both else np.nan]),
    )


def test_class_2_temporary_pair_and_class_3_prediction_keep_the_id() -> None:
    """Hidden from one camera of every subsystem → class 2 (cross line of cameras of different pairs); hidden
    everywhere → class 3 (prediction, ID reserved past the output horizon); back → re-identified, same ID."""
    rig = make_preset("paper")
    fusion = PaperFusion(rig, ["a", "b"], rate_hz=30.0)
    x = np.array([0.0, 0.0, 1000.0])
    other = np.array([300.0, 0.0, 1000.0])  # a second marker, always seen
    first = [_seen(rig, s, x if s < 2 else other, (3, 3), -1, 0) for s in range(4)]
    _, feedback = fusion.fuse(first, 0, 0)
    ids_x, ids_o = int(feedback[0].global_id[0]), int(feedback[2].global_id[0])
    assert {ids_x, ids_o} == {0, 1}
    for k in range(1, 4):
        both = [_seen(rig, s, x if s < 2 else other, (1, 1), ids_x if s < 2 else ids_o, k) for s in range(4)]
        frame, _ = fusion.fuse(both, k, 0)
    assert list(frame.marker_class) == [MarkerClass.SUBSYSTEM] * 2
    keep_other = [_seen(rig, 2, other, (1, 1), ids_o, 0), _seen(rig, 3, other, (1, 1), ids_o, 0)]
    # Cameras a (sub 0, left) and d (sub 1, right) still see it: a temporary pair of two different subsystems.
    pair = [_seen(rig, 0, x, (1, 0), ids_x, 4), _seen(rig, 1, x, (0, 1), ids_x, 4), *keep_other]
    frame, _ = fusion.fuse(pair, 4, 0)
    assert frame.marker_class[ids_x] == MarkerClass.TEMPORARY_PAIR
    np.testing.assert_allclose(frame.p_mm[ids_x], x, atol=1.0)
    for k in range(5, 15):  # hidden everywhere for 10 frames (0.33 s, past the 0.1 s output horizon)
        frame, _ = fusion.fuse(keep_other, k, 0)
        assert frame.marker_class[ids_x] == MarkerClass.PREDICTED
    assert np.isnan(frame.p_mm[ids_x, 0])  # an output gap, but the ID is reserved
    back = [_seen(rig, 0, x, (3, 3), -1, 15), _seen(rig, 1, x, (3, 3), -1, 15), *keep_other]
    frame, feedback = fusion.fuse(back, 15, 0)
    assert frame.marker_class[ids_x] == MarkerClass.NEW
    assert int(feedback[0].global_id[0]) == int(feedback[1].global_id[0]) == ids_x
    np.testing.assert_allclose(frame.p_mm[ids_x], x, atol=1.0)


def _blobs(sub: Subsystem, x: np.ndarray, frame: int) -> tuple[Blobs2D, Blobs2D]:
    """The blobs of the points x (K, 3) in both cameras of `sub`."""
    left, right = sub.cam
    return tuple(Blobs2D(c.id, frame, 0, c.project(x)) for c in (left, right))  # type: ignore[return-value]


def test_subsystem_keeps_two_markers_apart_when_closer_than_the_2d_gate() -> None:
    """Two markers ~6 px apart in both images (within each other's 8 px gate): every track keeps its marker."""
    sub = Subsystem(0, make_preset("paper"), (0, 1))
    x = np.array([[0.0, 0.0, 1000.0], [0.0, 40.0, 1000.0]])
    for k in range(6):
        x_k = x + np.array([2.0 * k, 0.0, 0.0])
        out = sub.step(*_blobs(sub, x_k, k), k, 0)
        assert out.local_id.tolist() == [0, 1]
        np.testing.assert_allclose(out.p_mm, x_k, atol=0.5)
        assert (out.state == (TrackState.NEW if k == 0 else TrackState.RIGHT)).all()


def test_subsystem_takes_the_ids_fed_back_and_drops_ghosts() -> None:
    """Step 9 in a subsystem: a feedback naming some tracks sets their IDs; a GHOST_ID track is dropped."""
    sub = Subsystem(0, make_preset("paper"), (0, 1))
    x = np.array([[0.0, 0.0, 1000.0], [200.0, 0.0, 1000.0], [0.0, 200.0, 1000.0]])
    out = sub.step(*_blobs(sub, x, 0), 0, 0)
    assert out.local_id.tolist() == [0, 1, 2]
    sub.apply_feedback(Feedback(0, 0, np.array([2, 0]), np.array([5, GHOST_ID]), np.full((2, 3), np.nan)))
    out = sub.step(*_blobs(sub, x, 1), 1, 0)
    # Track 0 is gone; its blobs come back as a new track 3. Track 1 was not named, track 2 is marker 5.
    assert dict(zip(out.local_id.tolist(), out.global_id.tolist(), strict=True)) == {1: -1, 2: 5, 3: -1}
    sub.apply_feedback(Feedback(0, 1, out.local_id, np.array([7, 5, 0]), x[[1, 2, 0]]))
    out = sub.step(*_blobs(sub, x, 2), 2, 0)
    assert out.global_id.tolist() == [7, 5, 0]


def test_epipolar_distance_without_a_line_is_never_a_match() -> None:
    """A point with no epipolar line (here: an undefined one) is never a stereo match, and warns nothing."""
    sub = Subsystem(0, make_preset("paper"), (0, 1))
    xl = np.array([[np.nan, 0.0], [0.01, 0.02]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = epipolar_distance_px(sub.E, xl, np.zeros((2, 2)), sub.focal_px)
    assert (d[0] > 1e6).all()
    assert np.isfinite(d[1]).all() and (d[1] < 1e6).all()


def _tracks(
    sub: int, frame: int, rows: list[tuple[int, int, tuple[float, float, float], int]]
) -> LocalTracks:
    """rows: (local id, global id, position mm, state in both cameras)."""
    return LocalTracks(
        subsystem_id=sub,
        cameras=(2 * sub, 2 * sub + 1),
        frame_index=frame,
        t_ns=0,
        local_id=np.array([r[0] for r in rows]),
        global_id=np.array([r[1] for r in rows]),
        state=np.array([[r[3], r[3]] for r in rows], dtype=np.int8),
        uv_px=np.full((len(rows), 2, 2), np.nan),
        p_mm=np.array([r[2] for r in rows], dtype=float),
        residual_mm=np.full(len(rows), 0.5),
    )


def test_a_subsystem_never_holds_one_global_id_on_two_tracks() -> None:
    """A marker back after an occlusion as a new track takes its ID; the track that carried the ID through the
    occlusion must give it up, and two tracks of one subsystem with one ID are not averaged into one marker."""
    fusion = get_mode("paper", rig=make_preset("paper"), labels=["m"], rate_hz=30.0)
    here = (500.0, 0.0, 1000.0)
    for frame in range(3):
        _, feedback = fusion.fuse([_tracks(0, frame, [(1, 0 if frame else -1, here, 1)])], frame, 0)
    nan = (np.nan, np.nan, np.nan)
    # Frame 3: the old track is occluded (no 3D), a new track at the marker's place has no ID yet.
    _, feedback = fusion.fuse(
        [_tracks(0, 3, [(1, 0, nan, int(TrackState.OCCLUDED)), (2, -1, here, 1)])], 3, 0
    )
    gids = dict(zip(feedback[0].local_id.tolist(), feedback[0].global_id.tolist(), strict=True))
    assert gids[2] == 0
    assert gids[1] != 0
    # Frame 4: a subsystem's wrong match left the ID on two visible tracks 60 mm apart: the one nearer the
    # prediction keeps it, and the fused position is that track's, not the mean of the two.
    far = (500.0, 0.0, 1060.0)
    frame, feedback = fusion.fuse([_tracks(0, 4, [(2, 0, here, 1), (3, 0, far, 1)])], 4, 0)
    np.testing.assert_allclose(frame.p_mm[0], here, atol=1.0)
    assert sorted(feedback[0].global_id.tolist()).count(0) == 1
