"""Constants and small array helpers that the `nview` modules share.

Owns the marker classes as ints, `INF`/`BIG`, the array types and a few vectorised helpers (row norms and dots,
run expansion, packed pair indices, a fast nanmedian). Not here: anything that knows the mode's state.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from mvcap.messages import MarkerClass

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

INF = np.inf
BIG = 1e12
EYE3 = np.eye(3)
SUBSYSTEM, NEW, PREDICTED = int(MarkerClass.SUBSYSTEM), int(MarkerClass.NEW), int(MarkerClass.PREDICTED)


def norm3(v: FloatArray) -> FloatArray:
    """Euclidean length over the last axis of (..., 3) vectors (no reduction over a 3-long axis)."""
    return np.asarray(np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2 + v[..., 2] ** 2), dtype=np.float64)


def dot3(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise dot products of (G, 3) vectors."""
    return np.asarray(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2], dtype=np.float64)


def expand(start: IntArray, count: IntArray) -> tuple[IntArray, IntArray]:
    """Runs [start, start + count) (R,) laid end to end: owner run (E,) and position start + k (E,) of each."""
    total = int(count.sum())
    owner = np.repeat(np.arange(count.size), count)
    return owner, np.arange(total) + np.repeat(start - (np.cumsum(count) - count), count)


@lru_cache(maxsize=64)
def pairs_of(n: int) -> tuple[IntArray, IntArray]:
    """Index pairs i < j of n items (read-only; `np.triu_indices(n, 1)` once per n)."""
    i, j = np.triu_indices(n, 1)
    i.flags.writeable = j.flags.writeable = False
    return i, j


@lru_cache(maxsize=8)
def pair_index(n: int) -> IntArray:
    """(n, n) position of pair (i, j) in the packed i < j order of `pairs_of(n)`, symmetric; the diagonal
    points at the extra entry P = n(n−1)/2 (read-only)."""
    i, j = pairs_of(n)
    idx = np.full((n, n), i.size, dtype=np.int64)
    idx[i, j] = idx[j, i] = np.arange(i.size)
    idx.flags.writeable = False
    return idx


def nanmedian_last(a: FloatArray) -> FloatArray:
    """`np.nanmedian(a, axis=-1)` (the mean of the two middle values of the non-NaN ones; NaN where none) by one
    sort: numpy's own is slow on small arrays."""
    s = np.sort(a, axis=-1)  # NaN last
    c = np.count_nonzero(~np.isnan(a), axis=-1)
    lo = np.take_along_axis(s, np.maximum((c - 1) // 2, 0)[..., None], -1)[..., 0]
    hi = np.take_along_axis(s, (c // 2)[..., None], -1)[..., 0]
    return np.asarray(np.where(c > 0, (lo + hi) / 2, np.nan), dtype=np.float64)
