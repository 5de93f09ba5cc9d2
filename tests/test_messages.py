"""The binary form of `Blobs2D` that capture nodes send: exact round trip and clear errors on bad bytes."""

from __future__ import annotations

import numpy as np
import pytest

from mvcap.messages import Blobs2D


def _blobs(n: int) -> Blobs2D:
    rng = np.random.default_rng(n)
    return Blobs2D(
        camera_id=7,
        frame_index=123456789012,
        t_ns=987654321987654321,
        xy_px=rng.uniform(0, 752, (n, 2)),
        area_px=rng.uniform(4, 80, n),
        radius_px=rng.uniform(1, 5, n),
        roundness=rng.uniform(0.3, 1, n),
        peak=rng.uniform(60, 255, n),
        merged=rng.random(n) < 0.3,
        moments_px2=rng.uniform(0.2, 9, (n, 3)),
        peak_count=rng.integers(1, 4, n),
    )


@pytest.mark.parametrize("n", [0, 1, 25])
def test_blobs_bytes_round_trip_is_exact(n: int) -> None:
    b = _blobs(n)
    back = Blobs2D.from_bytes(b.to_bytes())
    assert (back.camera_id, back.frame_index, back.t_ns) == (b.camera_id, b.frame_index, b.t_ns)
    for name in ("xy_px", "area_px", "radius_px", "roundness", "peak", "merged", "moments_px2", "peak_count"):
        assert np.array_equal(getattr(back, name), getattr(b, name)), name
    assert back.xy_px.shape == (n, 2) and back.moments_px2.shape == (n, 3)


def test_blobs_bytes_read_at_an_offset_after_a_header() -> None:
    b = _blobs(3)
    back = Blobs2D.from_bytes(b"XYZ" + b.to_bytes(), offset=3)
    assert np.array_equal(back.xy_px, b.xy_px)


def test_blobs_without_optional_columns_round_trip_as_nan() -> None:
    b = Blobs2D(1, 2, 3, np.array([[10.0, 20.0]]))
    back = Blobs2D.from_bytes(b.to_bytes())
    assert np.array_equal(back.xy_px, b.xy_px)
    assert np.isnan(back.area_px).all() and not back.merged.any()
    assert np.isnan(back.moments_px2).all() and not back.peak_count.any()


def test_format_1_bytes_from_an_older_node_still_read() -> None:
    """A node still on format 1 (no moments, no peak count) sends 49 bytes a blob: read, shape unknown."""
    b = _blobs(5)
    v1 = b.to_bytes()[: 24 + 49 * 5]  # the header and format 1's columns: format 2 only appends
    back = Blobs2D.from_bytes(v1)
    assert np.array_equal(back.xy_px, b.xy_px) and np.array_equal(back.merged, b.merged)
    assert np.isnan(back.moments_px2).all() and back.moments_px2.shape == (5, 3)
    assert not back.peak_count.any()


def test_blobs_shape_survives_the_json_form() -> None:
    b = _blobs(3)
    back = Blobs2D.from_dict(b.to_dict())
    np.testing.assert_allclose(back.moments_px2, b.moments_px2, atol=1e-4)
    assert np.array_equal(back.peak_count, b.peak_count)
    old = {k: v for k, v in b.to_dict().items() if k not in ("moments_px2", "peak_count")}
    assert np.isnan(Blobs2D.from_dict(old).moments_px2).all()  # a recording from before the shape fields


def test_truncated_blobs_bytes_name_what_is_missing() -> None:
    data = _blobs(4).to_bytes()
    with pytest.raises(ValueError, match=r"4 blobs need 296 bytes after the header \(196 in format 1\)"):
        Blobs2D.from_bytes(data[:-1])
    with pytest.raises(ValueError, match="shorter than the header"):
        Blobs2D.from_bytes(data[:5])
