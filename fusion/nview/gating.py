"""Steps 2–3 of `nview`: which blobs fall in a marker's gate, and the per-camera assignment of blobs to markers.

Owns the gating searches (`gate_px`: blobs within each prediction's pixel radius; `nearest_blob`: a point's
nearest free blob per camera), both exact and by a sorted sweep beyond `_DENSE_LIMIT` triples, and
`assign_sparse`, the Hungarian assignment per camera of the gated pairs (the NumPy reference of
`mvcap.kernels.gate_assign`, which leaves its Hungarian cases to `hungarian_cameras`). Not here: the gates' sizes (the mode's
`_assign_2d` builds them from the filter's covariance), triangulation.
"""

from __future__ import annotations

import numpy as np

from fusion.assignment import linear_sum_assignment
from fusion.nview.common import BIG, INF, BoolArray, FloatArray, IntArray, expand


def assign_sparse(
    cam: IntArray, row: IntArray, col: IntArray, cost: FloatArray, n_cam: int, n_row: int, n_col: int
) -> IntArray:
    """Gated assignment per camera of the gated pairs (E,) (camera, marker row, blob col, cost), in (row,
    camera, col) order. → blob index per (row, camera) (n_row, n_cam), -1 = none.

    A marker with one gated blob that no other marker gates takes it directly; only the conflicting rows of a
    camera go through the Hungarian method (an exact decomposition: those rows share no blob with the others).
    """
    out = np.full((n_row, n_cam), -1, dtype=np.int64)
    if cam.size == 0:
        return out
    row_key, col_key = row * n_cam + cam, cam * n_col + col
    row_deg = np.bincount(row_key, minlength=n_cam * n_row)
    col_deg = np.bincount(col_key, minlength=n_cam * n_col)
    simple = (row_deg[row_key] == 1) & (col_deg[col_key] == 1)
    out[row[simple], cam[simple]] = col[simple]
    hard = np.flatnonzero(~simple)
    if hard.size == 0:
        return out
    hard = hard[np.argsort(cam[hard], kind="stable")]  # by camera, each in (row, col) order
    for e in np.split(hard, np.flatnonzero(np.diff(cam[hard])) + 1):  # one camera's conflicting rows
        re, ce = row[e], col[e]  # rows ascending
        if re[0] == re[-1] or (ce == ce[0]).all():  # one row or one blob (the usual: 2 markers, 1 blob)
            best = e[np.argmin(cost[e])]  # what the Hungarian method picks, ties to the first
            out[row[best], cam[best]] = col[best]
            continue
        _hungarian(cam, row, col, cost, e, out)
    return out


def hungarian_cameras(
    cam: IntArray, row: IntArray, col: IntArray, cost: FloatArray, left: IntArray, out: IntArray
) -> None:
    """The Hungarian method on the edges `left` of `assign_sparse`'s edges (by camera, each camera's in edge
    order) that `mvcap.kernels.gate_assign` left to it, into out (n_row, n_cam)."""
    if left.size:
        for e in np.split(left, np.flatnonzero(np.diff(cam[left])) + 1):
            _hungarian(cam, row, col, cost, e, out)


def _hungarian(
    cam: IntArray, row: IntArray, col: IntArray, cost: FloatArray, e: IntArray, out: IntArray
) -> None:
    """One camera's conflicting edges e (in (row, col) order) assigned by the Hungarian method."""
    re, ce = row[e], col[e]
    rows, cols = np.unique(re), np.unique(ce)
    sub = np.full((rows.size, cols.size), BIG)
    sub[np.searchsorted(rows, re), np.searchsorted(cols, ce)] = cost[e]
    r, c = linear_sum_assignment(sub)
    ok = sub[r, c] < BIG
    out[rows[r[ok]], cam[e[0]]] = cols[c[ok]]


# Beyond this many (query, camera, blob) distances a frame's gating sorts the blobs instead (`_near_pairs`).
_DENSE_LIMIT = 24_000


def gate_px(uv: FloatArray, pred: FloatArray, lim: FloatArray) -> tuple[IntArray, FloatArray, FloatArray]:
    """Blobs uv (C, B, 2) within the squared pixel radius lim (T, C) (< 0: none) of predictions pred (T, C, 2):
    flat (T, C, B) indices (E,) ascending, and the offsets blob − prediction (E,), (E,) px.

    Every distance when T·C·B is small; else only blobs within each radius along u (`_near_pairs`): the same
    triples, found in O((T·C + B) log B + E)."""
    n_t, n_cam = lim.shape
    n_blob = uv.shape[1]
    if n_t * n_cam * n_blob <= _DENSE_LIMIT:
        rx = uv[None, :, :, 0] - pred[:, :, 0, None]  # (T, C, B)
        ry = uv[None, :, :, 1] - pred[:, :, 1, None]
        e = np.flatnonzero(rx * rx + ry * ry <= lim[:, :, None])
        return e, rx.ravel()[e], ry.ravel()[e]
    blob, bu, bv = _finite_blobs(uv, np.ones(uv.shape[:2], dtype=bool))
    pu, pv, lim_f = pred[..., 0].ravel(), pred[..., 1].ravel(), lim.ravel()
    tc = np.flatnonzero((lim_f >= 0.0) & np.isfinite(pu) & np.isfinite(pv))  # flat (T, C) of each query
    lim_q, pu, pv = lim_f[tc], pu[tc], pv[tc]
    q, k = _near_pairs(bu, blob // n_blob, tc % n_cam, pu, np.sqrt(lim_q))
    rx, ry = bu[k] - pu[q], bv[k] - pv[q]
    hit = rx * rx + ry * ry <= lim_q[q]
    e = tc[q[hit]] * n_blob + blob[k[hit]] % n_blob
    order = np.argsort(e)
    return e[order], rx[hit][order], ry[hit][order]


def _finite_blobs(uv: FloatArray, ok: BoolArray) -> tuple[IntArray, FloatArray, FloatArray]:
    """The blobs of uv (C, B, 2) where `ok` (C, B) and both coordinates are finite: flat (C, B) index (N,)
    ascending, u (N,) and v (N,) px."""
    u, v = uv[..., 0].ravel(), uv[..., 1].ravel()
    blob = np.flatnonzero(ok.ravel() & np.isfinite(u) & np.isfinite(v))
    return blob, u[blob], v[blob]


def nearest_blob(
    uv: FloatArray, free: BoolArray, proj: FloatArray, valid: BoolArray, radius_px: float
) -> IntArray:
    """Nearest blob of uv (C, B, 2) where `free` (C, B) to each point's projection proj (K, C, 2) where `valid`
    (K, C), within `radius_px`: blob index (K, C), -1 = none; ties go to the lower index (as `np.argmin`).

    Every distance when K·C·B is small, else only the blobs `_near_pairs` finds within the radius along u."""
    k, n_cam = valid.shape
    n_blob = uv.shape[1]
    if k * n_cam * n_blob <= _DENSE_LIMIT:
        fuv = np.where(free[..., None], uv, np.nan)  # (C, B, 2)
        dx = proj[:, :, None, 0] - fuv[None, :, :, 0]  # (K, C, B)
        dy = proj[:, :, None, 1] - fuv[None, :, :, 1]
        dist = np.sqrt(dx * dx + dy * dy)
        dist[~np.isfinite(dist)] = INF
        near = np.argmin(dist, axis=2)
        return np.asarray(np.where((dist.min(axis=2) <= radius_px) & valid, near, -1), dtype=np.int64)
    blob, bu, bv = _finite_blobs(uv, free)
    pu, pv = proj[..., 0].ravel(), proj[..., 1].ravel()
    kc = np.flatnonzero(valid.ravel() & np.isfinite(pu) & np.isfinite(pv))  # flat (K, C) of each query
    pu, pv = pu[kc], pv[kc]
    q, j = _near_pairs(bu, blob // n_blob, kc % n_cam, pu, np.full(kc.size, radius_px))
    dx, dy = pu[q] - bu[j], pv[q] - bv[j]
    dist = np.sqrt(dx * dx + dy * dy)
    hit = np.flatnonzero(dist <= radius_px)
    out = np.full(k * n_cam, -1, dtype=np.int64)
    if hit.size == 0:
        return out.reshape(k, n_cam)
    # By query, then blob (ascending with j): the first of a query's nearest is the lowest index among ties.
    hit = hit[np.argsort(q[hit] * blob.size + j[hit])]
    q, j, dist = q[hit], j[hit], dist[hit]
    start = np.flatnonzero(np.r_[True, q[1:] != q[:-1]])
    at_min = np.flatnonzero(
        dist == np.repeat(np.minimum.reduceat(dist, start), np.diff(np.r_[start, q.size]))
    )
    first = at_min[np.r_[True, q[at_min[1:]] != q[at_min[:-1]]]]
    out[kc[q[first]]] = blob[j[first]] % n_blob
    return out.reshape(k, n_cam)


def _near_pairs(
    bu: FloatArray, b_cam: IntArray, q_cam: IntArray, q_u: FloatArray, q_r: FloatArray
) -> tuple[IntArray, IntArray]:
    """Blobs of abscissae bu (N,) px in cameras b_cam (N,) within |Δu| ≤ q_r (Q,) of the queries q_u (Q,) in
    cameras q_cam (Q,) (all finite): pairs (query, blob) (E,), (E,), a few beyond the radius included.

    A sweep along u: the blobs sorted by (camera, u) once, the queries too, and each query's window read as one
    contiguous run by a binary search of sorted keys: O((N + Q) log N + E) instead of O(Q·N)."""
    if bu.size == 0 or q_cam.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    r = q_r * (1.0 + 1e-9) + 1e-6  # a margin for the rounding of the keys: the caller tests exactly
    r_max = float(r.max())
    lo, hi = float(bu.min()) - r_max - 1.0, float(bu.max()) + r_max + 1.0
    # Key = camera · width + u − origin; queries clipped to [lo, hi] (a clipped window still misses every blob,
    # as the query did) keep every window inside its own camera's span of keys.
    width, origin = hi - lo + 2.0 * r_max + 2.0, lo - r_max - 1.0
    kb = b_cam * width + (bu - origin)
    order = np.argsort(kb)
    kb = kb[order]
    kq = q_cam * width + (np.clip(q_u, lo, hi) - origin)
    qo = np.argsort(kq)  # sorted needles: the binary searches are much faster
    kq, r = kq[qo], r[qo]
    start = np.searchsorted(kb, kq - r, side="left")
    own, pos = expand(start, np.searchsorted(kb, kq + r, side="right") - start)
    return qo[own], order[pos]
