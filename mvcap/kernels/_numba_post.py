"""The compiled kernels of the post-fusion stages (rigid bodies, marker-set labelling): numba `@njit` functions
on plain arrays and scalars, as `mvcap.kernels._numba` (kept apart so that its cache stays valid when these
change). Each mirrors one NumPy reference (named in its docstring) operation for operation, so that the two
agree to rounding; `mvcap.kernels` wraps them with types. Untyped for mypy: only `mvcap.kernels` calls these.
"""

# mypy: ignore-errors
# ruff: noqa: PLR0912, C901  (kernels: long loops, spelled out for the compiler)

from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


# -- rigid bodies (reference: fusion.rigid.RigidBodyTracker._batch_gated) ----------------------------------------


@njit(**_JIT)
def _exp_rows(w, out):
    """`fusion.rigid._exp_batch`: rotation matrices (B, 3, 3) of rotation vectors (B, 3), the series of
    sin θ/θ and (1 − cos θ)/θ² when every θ² < 1e-2, else exact."""
    n = w.shape[0]
    th2 = np.empty(n)
    big = 0.0
    for b in range(n):
        th2[b] = w[b, 0] * w[b, 0] + w[b, 1] * w[b, 1] + w[b, 2] * w[b, 2]
        big = max(big, th2[b])
    for b in range(n):
        t2 = th2[b]
        if big < 1e-2:
            a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
            c = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        elif t2 < 1e-18:
            a, c = 1.0, 0.5
        else:
            th = math.sqrt(t2)
            a, c = math.sin(th) / th, (1.0 - math.cos(th)) / t2
        x, y, z = w[b, 0], w[b, 1], w[b, 2]
        k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
        for i in range(3):
            for j in range(3):
                kk = k[i, 0] * k[0, j] + k[i, 1] * k[1, j] + k[i, 2] * k[2, j]
                out[b, i, j] = (1.0 if i == j else 0.0) + a * k[i, j] + c * kk


@njit(**_JIT)
def rigid_gate(points, far, centred, centroid, centred_sq, count, p, r, v, w, dt, gate, fast_rms):
    """Step 1 of `fusion.rigid` for every tracked body at once (`RigidBodyTracker._batch_gated`): the
    prediction p + v·dt, exp(ω·dt)·R of each body (B,), its markers' nearest points (N, 3) and whether every
    marker has one inside the gate, and the Kabsch fit on them with its RMS. Bodies padded to Kmax markers
    (`far` pad rows 1e9 mm away, `centred` pad rows 0; `count` (B,) markers each). Returns good (B,) (every
    marker in the gate and RMS ≤ `fast_rms`), nearest (B, Kmax), R (B, 3, 3), t (B, 3), rms (B,), p_pred
    (B, 3), r_pred (B, 3, 3)."""
    n_b, k_max = far.shape[0], far.shape[1]
    n_p = points.shape[0]
    rot = np.empty((n_b, 3, 3))
    wdt = np.empty((n_b, 3))
    p_pred = np.empty((n_b, 3))
    for b in range(n_b):
        for i in range(3):
            wdt[b, i] = w[b, i] * dt[b]
            p_pred[b, i] = p[b, i] + v[b, i] * dt[b]
    _exp_rows(wdt, rot)
    r_pred = np.empty((n_b, 3, 3))
    for b in range(n_b):
        for i in range(3):
            for j in range(3):
                r_pred[b, i, j] = (
                    rot[b, i, 0] * r[b, 0, j] + rot[b, i, 1] * r[b, 1, j] + rot[b, i, 2] * r[b, 2, j]
                )
    good = np.zeros(n_b, np.bool_)
    nearest = np.zeros((n_b, k_max), np.int64)
    r_fit = np.zeros((n_b, 3, 3))
    t_fit = np.zeros((n_b, 3))
    rms = np.full(n_b, np.inf)
    h = np.empty((3, 3))
    for b in range(n_b):
        full = True
        g2 = gate[b] * gate[b]
        for k in range(k_max):
            x = (
                r_pred[b, 0, 0] * far[b, k, 0]
                + r_pred[b, 0, 1] * far[b, k, 1]
                + r_pred[b, 0, 2] * far[b, k, 2]
            )
            y = (
                r_pred[b, 1, 0] * far[b, k, 0]
                + r_pred[b, 1, 1] * far[b, k, 1]
                + r_pred[b, 1, 2] * far[b, k, 2]
            )
            z = (
                r_pred[b, 2, 0] * far[b, k, 0]
                + r_pred[b, 2, 1] * far[b, k, 1]
                + r_pred[b, 2, 2] * far[b, k, 2]
            )
            x, y, z = x + p_pred[b, 0], y + p_pred[b, 1], z + p_pred[b, 2]
            best, arg = np.inf, 0
            for n in range(n_p):
                dx, dy, dz = x - points[n, 0], y - points[n, 1], z - points[n, 2]
                d2 = dx * dx + dy * dy + dz * dz
                if d2 < best:
                    best, arg = d2, n
            nearest[b, k] = arg
            if k < count[b] and not best < g2:
                full = False
        if not full:
            continue
        kn = count[b]
        cq = np.zeros(3)
        q2 = 0.0
        for i in range(3):
            for j in range(3):
                h[i, j] = 0.0
        for k in range(k_max):
            q = points[nearest[b, k]]
            for i in range(3):
                for j in range(3):
                    h[i, j] += centred[b, k, i] * q[j]
            if k < kn:
                for i in range(3):
                    cq[i] += q[i]
                q2 += q[0] * q[0] + q[1] * q[1] + q[2] * q[2]
        for i in range(3):
            cq[i] /= kn
        u, sv, vt = np.linalg.svd(h)
        det = (
            u[0, 0] * (u[1, 1] * u[2, 2] - u[1, 2] * u[2, 1])
            - u[0, 1] * (u[1, 0] * u[2, 2] - u[1, 2] * u[2, 0])
            + u[0, 2] * (u[1, 0] * u[2, 1] - u[1, 1] * u[2, 0])
        ) * (
            vt[0, 0] * (vt[1, 1] * vt[2, 2] - vt[1, 2] * vt[2, 1])
            - vt[0, 1] * (vt[1, 0] * vt[2, 2] - vt[1, 2] * vt[2, 0])
            + vt[0, 2] * (vt[1, 0] * vt[2, 1] - vt[1, 1] * vt[2, 0])
        )  # det(U Vᵀ) = det U · det Vᵀ = ±1
        d = 1.0 if det > 0 else (-1.0 if det < 0 else 0.0)
        for i in range(3):
            for j in range(3):  # R = V diag(1, 1, d) Uᵀ
                r_fit[b, i, j] = vt[0, i] * u[j, 0] + vt[1, i] * u[j, 1] + d * vt[2, i] * u[j, 2]
        q2 -= kn * (cq[0] * cq[0] + cq[1] * cq[1] + cq[2] * cq[2])
        cross = sv[0] + sv[1] + d * sv[2]
        rms[b] = math.sqrt(max(q2 + centred_sq[b] - 2.0 * cross, 0.0) / kn)
        for i in range(3):
            t_fit[b, i] = cq[i] - (
                r_fit[b, i, 0] * centroid[b, 0]
                + r_fit[b, i, 1] * centroid[b, 1]
                + r_fit[b, i, 2] * centroid[b, 2]
            )
        good[b] = rms[b] <= fast_rms
    return good, nearest, r_fit, t_fit, rms, p_pred, r_pred


@njit(**_JIT)
def _log3(r, out):
    """`fusion.rigid.rotvec_log` into out (3,): the rotation vector of r (3, 3), angles up to π."""
    c = min(1.0, max(-1.0, (r[0, 0] + r[1, 1] + r[2, 2] - 1.0) / 2.0))
    th = math.acos(c)
    vx, vy, vz = r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]
    if th < 1e-7:
        out[0], out[1], out[2] = vx / 2.0, vy / 2.0, vz / 2.0
        return
    if math.pi - th < 1e-4:  # near π: the axis from the symmetric part
        axis = np.empty(3)
        for i in range(3):
            axis[i] = math.sqrt(max((r[i, i] + 1.0) / 2.0, 0.0))
        i = int(np.argmax(axis))
        ai = axis[i]
        for j in range(3):
            if j != i:
                axis[j] = (r[i, j] + r[j, i]) / (4 * ai)
        vi = vx if i == 0 else (vy if i == 1 else vz)
        if vi < 0:
            for j in range(3):
                axis[j] = -axis[j]
        norm = math.sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2])
        for j in range(3):
            out[j] = th * axis[j] / norm
        return
    k = th / (2.0 * math.sin(th))
    out[0], out[1], out[2] = vx * k, vy * k, vz * k


@njit(**_JIT)
def _exp3(x, y, z, out):
    """`fusion.rigid.rotvec_exp` into out (3, 3) (Rodrigues, exact)."""
    th2 = x * x + y * y + z * z
    if th2 < 1e-18:
        a, b = 1.0, 0.5
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    out[0, 0], out[0, 1], out[0, 2] = 1 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z
    out[1, 0], out[1, 1], out[1, 2] = a * z + b * x * y, 1 - b * (x * x + z * z), -a * x + b * y * z
    out[2, 0], out[2, 1], out[2, 2] = -a * y + b * x * z, a * x + b * y * z, 1 - b * (x * x + y * y)


@njit(**_JIT)
def _quat3(r, q):
    """`fusion.rigid.quat_from_matrix` into q (4,): (x, y, z, w), w ≥ 0 (Shepperd's method)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        x, y, z, w = (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4
        n = math.sqrt(x * x + y * y + z * z + w * w)
        q[0], q[1], q[2], q[3] = x / n, y / n, z / n, w / n
        return
    i = 0
    if r[1, 1] > r[i, i]:
        i = 1
    if r[2, 2] > r[i, i]:
        i = 2
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-300))
    q[i] = s / 4
    q[j] = (r[j, i] + r[i, j]) / s
    q[k] = (r[k, i] + r[i, k]) / s
    q[3] = (r[k, j] - r[j, k]) / s
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sign = 1.0 if q[3] / n >= 0 else -1.0
    for m in range(4):
        q[m] = sign * (q[m] / n)


@njit(**_JIT)
def rigid_correct(p_m, r_m, p_pred, r_pred, v, w, dt, alpha, beta, alpha_r, p_out, r_out, q_out):
    """`fusion.rigid._Track.correct` and `quat_from_matrix` for bodies (B,): the α-β update on SE(3) with the
    position residual and the rotation-vector residual log(R_m R_predᵀ) (gains (B,) each: the whole residual
    for a second sight or after coasting, the caller's), velocities v, ω (B, 3) in place when dt > 0, into
    p_out (B, 3), r_out (B, 3, 3) and the reported rotation's quaternion q_out (B, 4)."""
    rel = np.empty((3, 3))
    rr = np.empty(3)
    turn = np.empty((3, 3))
    for b in range(p_m.shape[0]):
        for i in range(3):
            for j in range(3):
                rel[i, j] = (
                    r_m[b, i, 0] * r_pred[b, j, 0]
                    + r_m[b, i, 1] * r_pred[b, j, 1]
                    + r_m[b, i, 2] * r_pred[b, j, 2]
                )
        _log3(rel, rr)
        ar = alpha_r[b]
        _exp3(ar * rr[0], ar * rr[1], ar * rr[2], turn)
        for i in range(3):
            for j in range(3):
                r_out[b, i, j] = (
                    turn[i, 0] * r_pred[b, 0, j] + turn[i, 1] * r_pred[b, 1, j] + turn[i, 2] * r_pred[b, 2, j]
                )
        k = beta[b] / dt[b] if dt[b] > 0 else 0.0
        for i in range(3):
            rp = p_m[b, i] - p_pred[b, i]
            p_out[b, i] = p_pred[b, i] + alpha[b] * rp
            if dt[b] > 0:
                v[b, i] = v[b, i] + k * rp
                w[b, i] = w[b, i] + k * rr[i]
        _quat3(r_out[b], q_out[b])


# -- labelling (reference: fusion.labeling.Labeller._check, _pair_costs) ---------------------------------------


@njit(**_JIT)
def label_check(where, edge_a, edge_b, edge_hard, edge_expect, edge_gate, strikes, min_bad_soft):
    """`Labeller._check`'s counts: per marker (M,) its seen rigid pairs (edges (E,)) kept or broken
    (|distance − expected| > gate), inside a segment (hard) or across; a marker breaking more of its segment's
    pairs than it keeps, or `min_bad_soft` or more stable pairs across and more than twice those it keeps, is
    suspect: its `strikes` (M,) grow by one, else go to 0, in place. Returns the segment pairs broken (M,)."""
    m = where.shape[0]
    h_bad, h_good = np.zeros(m, np.int64), np.zeros(m, np.int64)
    s_bad, s_good = np.zeros(m, np.int64), np.zeros(m, np.int64)
    for e in range(edge_a.shape[0]):
        a, b = edge_a[e], edge_b[e]
        dx, dy, dz = where[a, 0] - where[b, 0], where[a, 1] - where[b, 1], where[a, 2] - where[b, 2]
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        if not np.isfinite(dist):
            continue
        off = abs(dist - edge_expect[e]) > edge_gate[e]
        if edge_hard[e]:
            if off:
                h_bad[a] += 1
                h_bad[b] += 1
            else:
                h_good[a] += 1
                h_good[b] += 1
        elif off:
            s_bad[a] += 1
            s_bad[b] += 1
        else:
            s_good[a] += 1
            s_good[b] += 1
    for i in range(m):
        hard = h_bad[i] >= 1 and h_bad[i] > h_good[i]
        soft = s_bad[i] >= min_bad_soft and s_bad[i] > 2 * s_good[i] + h_good[i]
        strikes[i] = strikes[i] + 1 if hard or soft else 0
    return h_bad


@njit(**_JIT)
def _sum_row(v, n):
    """Σ v[:n] as NumPy sums a row of up to 128 (pairwise: in order below 8, else 8 running sums over the
    blocks of 8, combined as a tree, then the rest in order): the same bits."""
    if n < 8:
        res = -0.0
        for i in range(n):
            res += v[i]
        return res
    r0, r1, r2, r3, r4, r5, r6, r7 = v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7]
    i = 8
    while i < n - n % 8:
        r0, r1, r2, r3 = r0 + v[i], r1 + v[i + 1], r2 + v[i + 2], r3 + v[i + 3]
        r4, r5, r6, r7 = r4 + v[i + 4], r5 + v[i + 5], r6 + v[i + 6], r7 + v[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += v[i]
        i += 1
    return res


@njit(**_JIT)
def _pair_cost(x, mark, where, k, n_k, expect, tol, rigid, buf):
    """`Labeller._costs` of position x (3,) as marker `mark`: Σ over the partners k[:n_k] of its rigid pairs of
    min(|‖x − where_k‖ − expected| / tol, 3)²."""
    for i in range(n_k):
        j = k[i]
        dx, dy, dz = x[0] - where[j, 0], x[1] - where[j, 1], x[2] - where[j, 2]
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        r = min(abs(d - expect[mark, j]) / tol[mark, j], 3.0)
        buf[i] = r * r if rigid[mark, j] else 0.0
    return _sum_row(buf, n_k)


@njit(**_JIT)
def pair_costs(a, cand, where, expect, tol, rigid):
    """`Labeller._pair_costs`: for each b in `cand` (n,), the costs (n,) of tracks a and b as labelled (a as a,
    b as b) and swapped, against every labelled marker (finite `where` row) but a and b."""
    m = where.shape[0]
    lab = np.empty(m, np.int64)
    n_lab = 0
    for j in range(m):
        if np.isfinite(where[j, 0]) and np.isfinite(where[j, 1]) and np.isfinite(where[j, 2]):
            lab[n_lab] = j
            n_lab += 1
    now, swapped = np.empty(cand.shape[0]), np.empty(cand.shape[0])
    k = np.empty(m, np.int64)
    buf = np.empty(m)
    for c in range(cand.shape[0]):
        b = cand[c]
        n_k = 0
        for i in range(n_lab):
            if lab[i] != a and lab[i] != b:
                k[n_k] = lab[i]
                n_k += 1
        xa, xb = where[a], where[b]
        aa = _pair_cost(xa, a, where, k, n_k, expect, tol, rigid, buf)
        bb = _pair_cost(xb, b, where, k, n_k, expect, tol, rigid, buf)
        ab = _pair_cost(xa, b, where, k, n_k, expect, tol, rigid, buf)
        ba = _pair_cost(xb, a, where, k, n_k, expect, tol, rigid, buf)
        now[c], swapped[c] = aa + bb, ab + ba
    return now, swapped
