"""Step 6a of `nview`: the geometry of new candidates, ray pairs of free blobs in different cameras.

Owns `pair_candidates` (the paper's cross line of every pair of free blobs, by `mvcap.geometry.midpoint_two_rays`,
pruned by the epipolar constraint beyond `_PAIR_LIMIT` pairs), `multi_pair_points` (beyond `POINT_LIMIT` of them,
one per small cell where three or more pairs agree) and `select_disjoint` (each blob in one candidate). Not here: which candidates become or take back a marker (`fusion.nview.births`).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from fusion.nview.common import EYE3, FloatArray, IntArray, dot3, expand, norm3, pairs_of
from mvcap import kernels
from mvcap.geometry import CameraStack, midpoint_two_rays


def pair_candidates(
    cams: CameraStack,
    cam_of: IntArray,
    xn: FloatArray,
    max_gap_mm: float,
    min_sin: float,
    min_depth_mm: float,
) -> tuple[FloatArray, FloatArray, IntArray, IntArray]:
    """Ray intersections of every pair of free blobs (G) in different cameras (`cam_of` (G,) ascending), the
    pairs far from the epipolar plane skipped unless there are few (`_epipolar_pairs`): points, gaps, blob
    pairs, in (i, j) order."""
    d = (np.column_stack([xn, np.ones(len(xn))])[:, None, :] @ cams.R[cam_of])[:, 0]  # Rᵀ on rows: world
    d /= norm3(d)[:, None]
    per_cam = np.bincount(cam_of)
    pruned = (len(xn) ** 2 - int((per_cam**2).sum())) // 2 > _PAIR_LIMIT
    if kernels.active():  # the compiled cross lines; the code below is their reference
        pairs = _epipolar_pairs(cams, cam_of, d, per_cam, max_gap_mm) if pruned else None
        return kernels.ray_pairs(cams.centers_mm, (cam_of, d), pairs, (min_sin, max_gap_mm, min_depth_mm))
    if pruned:
        i, j = _epipolar_pairs(cams, cam_of, d, per_cam, max_gap_mm)
    else:
        i, j = pairs_of(len(xn))
        keep = cam_of[i] != cam_of[j]
        i, j = i[keep], j[keep]
    cross = midpoint_two_rays(cams.centers_mm[cam_of[i]], d[i], cams.centers_mm[cam_of[j]], d[j], min_sin)
    ok = (cross.gap_mm <= max_gap_mm) & (cross.s > min_depth_mm) & (cross.t > min_depth_mm)  # NaN: parallel
    return cross.points_mm[ok], cross.gap_mm[ok], i[ok], j[ok]


# Beyond this many ray pairs in different cameras, acquisition prunes them by the epipolar constraint.
_PAIR_LIMIT = 3_000
_S_MIN = 0.25  # rays within asin(0.25) ≈ 14° of a baseline are paired with every ray of the other camera
_WIDE = 0.7  # ... and so is a ray whose epipolar window would exceed |sin Δφ| ≤ 0.7


def _epipolar_pairs(
    cams: CameraStack, cam_of: IntArray, d: FloatArray, per_cam: IntArray, max_gap_mm: float
) -> tuple[IntArray, IntArray]:
    """Pairs i < j (E,) of rays of unit directions d (G, 3) from cameras `cam_of` (G,) ascending (`per_cam`
    rays each) that may pass within `max_gap_mm` of each other: all of them, fewer than all pairs.

    Rays i, j of cameras a, b (baseline L e): gap = L |e·(dᵢ × dⱼ)| / |dᵢ × dⱼ| ≥ L sᵢ sⱼ |sin(φⱼ − φᵢ)|, with s
    and φ the length and angle of a ray's component ⊥ e (φ, mod π, names the ray's epipolar plane). So a ray i
    only meets rays j with |sin Δφ| ≤ κ / (sᵢ s_min), κ = gap / L, among those with sⱼ ≥ s_min: a window of
    φ read by binary search in the rays of b sorted by (camera pair, φ). Rays with sⱼ < s_min, and rays i
    whose window is wide, are paired with every ray of the other camera."""
    n_cam = len(cams.centers_mm)
    count = np.zeros(n_cam, dtype=np.int64)
    count[: per_cam.size] = per_cam
    off = np.cumsum(count) - count
    ca, cb = pairs_of(n_cam)
    pair = np.flatnonzero((count[ca] > 0) & (count[cb] > 0))  # camera pairs with rays on both sides
    ca, cb = ca[pair], cb[pair]
    ea, ra = expand(off[ca], count[ca])  # side a: (entry → pair, ray)
    eb, rb = expand(off[cb], count[cb])
    u, v, inv_len = _baselines(cams)
    sa, fa = _epipolar_angle(d[ra], u[pair[ea]], v[pair[ea]])
    sb, fb = _epipolar_angle(d[rb], u[pair[eb]], v[pair[eb]])
    kappa = (max_gap_mm * (1.0 + 1e-6) + 1e-6) * inv_len[pair[ea]]
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = kappa / (sa * _S_MIN)
    wide = ~(bound < _WIDE)  # NaN and inf too
    # Windows: the narrow rays of a in the rays of b with s ≥ s_min, each of those at φ − π, φ and φ + π.
    span = 4.0 * np.pi + 4.0
    hay = np.flatnonzero(sb >= _S_MIN)
    keys = (eb[hay] * span + fb[hay] + (np.pi + 1.0))[None, :] + np.array([[-np.pi], [0.0], [np.pi]])
    order = np.argsort(keys, axis=None)
    keys = keys.ravel()[order]
    hay_ray = np.tile(rb[hay], 3)[order]
    q = np.flatnonzero(~wide)
    kq = ea[q] * span + fa[q] + (np.pi + 1.0)
    w = np.arcsin(bound[q]) * (1.0 + 1e-9) + 1e-9
    qo = np.argsort(kq)  # sorted needles search faster
    q, kq, w = q[qo], kq[qo], w[qo]
    start = np.searchsorted(keys, kq - w, side="left")
    n_hit = np.searchsorted(keys, kq + w, side="right") - start
    own, pos = expand(start, n_hit)
    i_win, j_win = ra[q[own]], hay_ray[pos]
    # Wide rays of a with every ray of b; the rays of b near the baseline with every other ray of a.
    qw = np.flatnonzero(wide)
    own, j_wide = expand(off[cb[ea[qw]]], count[cb[ea[qw]]])
    i_wide = ra[qw[own]]
    near = np.flatnonzero(sb < _S_MIN)
    first_a = np.cumsum(count[ca]) - count[ca]  # each pair's first entry on side a
    own, ent = expand(first_a[eb[near]], count[ca[eb[near]]])
    keep = ~wide[ent]
    i_near, j_near = ra[ent[keep]], rb[near[own[keep]]]
    i = np.concatenate([i_win, i_wide, i_near])
    j = np.concatenate([j_win, j_wide, j_near])
    order = np.argsort(i * len(d) + j)
    return i[order], j[order]


def _epipolar_angle(d: FloatArray, u: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Length s (E,) and angle φ (E,) in [0, π] of the components of directions d (E, 3) in the planes (u, v)."""
    x, y = dot3(d, u), dot3(d, v)
    return np.sqrt(x * x + y * y), np.mod(np.arctan2(y, x), np.pi)


# Beyond this many ray-pair points (many cameras, many free blobs: a cold start of 32 cameras makes ~5,000),
# acquisition keeps one point per `cell` where ≥ 3 pairs agree (`multi_pair_points`).
POINT_LIMIT = 2_000


def multi_pair_points(X: FloatArray, gap: FloatArray, cell_mm: float, min_pairs: int = 3) -> IntArray:
    """Indices (ascending) of the smallest-gap point of each cell of side `cell_mm` whose 3×3×3 cells hold ≥
    `min_pairs` of the points X (K, 3). A marker seen by m cameras makes m(m−1)/2 pair points within about the
    triangulation noise of each other, so one per cell loses nothing of it; a chance crossing of two rays
    (a ghost) is alone. Markers seen by two cameras only wait for a frame with fewer free blobs."""
    q = np.floor(X / cell_mm).astype(np.int64)
    q -= q.min(axis=0) - 1  # ≥ 1: the neighbours' keys stay ≥ 0 and distinct
    span = q.max(axis=0) + 2
    key = (q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2]
    order = np.lexsort((gap, key))
    ks = key[order]
    first = np.ones(len(ks), dtype=bool)
    first[1:] = ks[1:] != ks[:-1]
    starts = np.flatnonzero(first)
    cells, count = ks[starts], np.diff(np.append(starts, len(ks)))
    step = np.array([-1, 0, 1])
    off = ((step[:, None, None] * span[1] + step[None, :, None]) * span[2] + step[None, None, :]).ravel()
    near = cells[:, None] + off[None, :]
    pos = np.minimum(np.searchsorted(cells, near), len(cells) - 1)
    n_near = np.where(cells[pos] == near, count[pos], 0).sum(axis=1)
    return np.sort(order[starts][n_near >= min_pairs])


def select_disjoint(blob_of: IntArray, score: FloatArray) -> IntArray:
    """Greedy set packing: candidates (K) by descending score, each blob (K, C) index, -1 = none, used once."""
    taken: set[tuple[int, int]] = set()
    keep: list[int] = []
    rows = blob_of.tolist()  # plain ints: the loop runs over candidates, not numpy scalars
    for k in np.argsort(-score, kind="stable").tolist():
        keys = [(c, b) for c, b in enumerate(rows[k]) if b >= 0]
        if taken.isdisjoint(keys):
            taken.update(keys)
            keep.append(k)
    return np.asarray(keep, dtype=np.int64)


@lru_cache(maxsize=8)
def _baselines(cams: CameraStack) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per camera pair a < b (in `pairs_of(C)` order): unit vectors u and v (P, 3) that make an orthonormal
    frame with the baseline from a to b, and 1 / the baseline's length (P,), 1/mm (inf where 0)."""
    a, b = pairs_of(len(cams.centers_mm))
    e = cams.centers_mm[b] - cams.centers_mm[a]
    length = norm3(e)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_len = 1.0 / length
        e = e * inv_len[:, None]
    e = np.where(np.isfinite(e), e, 0.0)
    helper = EYE3[np.argmin(np.abs(e), axis=1)]  # the axis least along the baseline
    u = np.cross(e, helper)
    u /= np.maximum(norm3(u), 1e-300)[:, None]
    return u, np.cross(e, u), inv_len
