"""The paper mode against the paper's own numbers (Tables I and II) and its gates, through the real code."""

from __future__ import annotations

import numpy as np

from fusion.filter import AlphaBetaFilter, FilterConfig
from fusion.modes import get_mode, mode_names
from fusion.paper import PaperFusion
from fusion.subsystem import GHOST_ID
from mvcap.messages import LocalTracks, MarkerClass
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
