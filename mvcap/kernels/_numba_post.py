"""The compiled kernels of the post-fusion stages (rigid bodies, marker-set labelling) and of `nview`'s
re-identification, which shares their sums and their Kabsch rotation: numba `@njit` functions on plain arrays
and scalars, as `mvcap.kernels._numba` (kept apart so that its cache stays valid when these change). Each
mirrors one NumPy reference (named in its docstring) operation for operation, so that the two agree to
rounding; `mvcap.kernels` wraps them with types. Untyped for mypy: only `mvcap.kernels` calls these.
"""

# mypy: ignore-errors
# ruff: noqa: PLR0912, C901  (kernels: long loops, spelled out for the compiler)

from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}
_JIT_HOLD = {**_JIT, "nogil": False}  # the fusion thread keeps the GIL (`_numba`)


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
    k = np.empty((3, 3))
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
        k[0, 0], k[0, 1], k[0, 2] = 0.0, -z, y
        k[1, 0], k[1, 1], k[1, 2] = z, 0.0, -x
        k[2, 0], k[2, 1], k[2, 2] = -y, x, 0.0
        for i in range(3):
            for j in range(3):
                kk = k[i, 0] * k[0, j] + k[i, 1] * k[1, j] + k[i, 2] * k[2, j]
                out[b, i, j] = (1.0 if i == j else 0.0) + a * k[i, j] + c * kk


@njit(**_JIT)
def _predict_rows(p, r, v, w, dt, p_pred, r_pred):
    """`fusion.rigid._gate_reference`'s prediction of bodies (B,): p + v·dt and exp(ω·dt)·R (`_exp_rows`, the
    series chosen for the whole batch)."""
    n_b = p.shape[0]
    rot = np.empty((n_b, 3, 3))
    wdt = np.empty((n_b, 3))
    for b in range(n_b):
        for i in range(3):
            wdt[b, i] = w[b, i] * dt[b]
            p_pred[b, i] = p[b, i] + v[b, i] * dt[b]
    _exp_rows(wdt, rot)
    for b in range(n_b):
        for i in range(3):
            for j in range(3):
                r_pred[b, i, j] = (
                    rot[b, i, 0] * r[b, 0, j] + rot[b, i, 1] * r[b, 1, j] + rot[b, i, 2] * r[b, 2, j]
                )


@njit(**_JIT)
def _proper_rotation(h, r_out):
    """`mvcap.geometry.proper_rotation` of h (3, 3) into r_out (3, 3): R = V diag(1, 1, d) Uᵀ of H = U Σ Vᵀ,
    d = det(U Vᵀ); returns the cross term tr(R H) = σ₁ + σ₂ + d·σ₃. The SVD by one-sided Jacobi (Hestenes:
    plane rotations on the right until H V has orthogonal columns, U Σ): a few sweeps of 3 rotations, a tenth
    of LAPACK's call on a 3 × 3; U's third column is u₁ × u₂, so a tiny σ₃ (a planar body) costs no accuracy.
    The same R as LAPACK's to rounding wherever R is unique (σ₂ > σ₃); `_proper_rotation_lapack` below it."""
    a = np.empty((3, 3))
    v = np.zeros((3, 3))
    for i in range(3):
        v[i, i] = 1.0
        for j in range(3):
            a[i, j] = h[i, j]
    for _sweep in range(30):
        rotated = False
        for p, q in ((0, 1), (0, 2), (1, 2)):
            al = a[0, p] * a[0, p] + a[1, p] * a[1, p] + a[2, p] * a[2, p]
            be = a[0, q] * a[0, q] + a[1, q] * a[1, q] + a[2, q] * a[2, q]
            ga = a[0, p] * a[0, q] + a[1, p] * a[1, q] + a[2, p] * a[2, q]
            if abs(ga) <= 1e-16 * math.sqrt(al * be):
                continue
            rotated = True
            ze = (be - al) / (2.0 * ga)
            t = math.copysign(1.0, ze) / (abs(ze) + math.sqrt(1.0 + ze * ze))
            c = 1.0 / math.sqrt(1.0 + t * t)
            s = c * t
            for i in range(3):
                x, y = a[i, p], a[i, q]
                a[i, p], a[i, q] = c * x - s * y, s * x + c * y
                x, y = v[i, p], v[i, q]
                v[i, p], v[i, q] = c * x - s * y, s * x + c * y
        if not rotated:
            break
    n0 = math.sqrt(a[0, 0] * a[0, 0] + a[1, 0] * a[1, 0] + a[2, 0] * a[2, 0])
    n1 = math.sqrt(a[0, 1] * a[0, 1] + a[1, 1] * a[1, 1] + a[2, 1] * a[2, 1])
    n2 = math.sqrt(a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2] + a[2, 2] * a[2, 2])
    k3 = 0 if n0 <= n1 and n0 <= n2 else (1 if n1 <= n2 else 2)  # the smallest singular value's column
    k1, k2 = (1, 2) if k3 == 0 else ((0, 2) if k3 == 1 else (0, 1))
    s1, s2 = (n0, n1, n2)[k1], (n0, n1, n2)[k2]
    if not s2 > 1e-200 * s1 or not np.isfinite(s1):
        return _proper_rotation_lapack(h, r_out)  # rank 1 or worse (collinear points), or not finite
    u1 = np.empty(3)
    u2 = np.empty(3)
    for i in range(3):
        u1[i], u2[i] = a[i, k1] / s1, a[i, k2] / s2
    u3x, u3y, u3z = (
        u1[1] * u2[2] - u1[2] * u2[1],
        u1[2] * u2[0] - u1[0] * u2[2],
        u1[0] * u2[1] - u1[1] * u2[0],
    )
    s3 = u3x * a[0, k3] + u3y * a[1, k3] + u3z * a[2, k3]  # signed: H v₃ = s3 u₃
    det_v = (
        v[0, k1] * (v[1, k2] * v[2, k3] - v[2, k2] * v[1, k3])
        - v[1, k1] * (v[0, k2] * v[2, k3] - v[2, k2] * v[0, k3])
        + v[2, k1] * (v[0, k2] * v[1, k3] - v[1, k2] * v[0, k3])
    )
    d = 1.0 if det_v > 0 else -1.0  # det U = +1 by construction: d = det V
    u3 = (u3x, u3y, u3z)
    for i in range(3):
        for j in range(3):
            r_out[i, j] = v[i, k1] * u1[j] + v[i, k2] * u2[j] + d * v[i, k3] * u3[j]
    return s1 + s2 + d * s3


@njit(**_JIT)
def _proper_rotation_lapack(h, r_out):
    """`_proper_rotation` by LAPACK's SVD (as `mvcap.geometry.proper_rotation`): its degenerate cases."""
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
        for j in range(3):
            r_out[i, j] = vt[0, i] * u[j, 0] + vt[1, i] * u[j, 1] + d * vt[2, i] * u[j, 2]
    return sv[0] + sv[1] + d * sv[2]


@njit(**_JIT)
def _gate_fit(b, points, cand, n_p, far, centred, centroid, centred_sq, count, p_pred, r_pred, gate, nearest, r_fit,
              t_fit, rms, h):  # fmt: skip
    """Body b of `rigid_gate`: its markers' nearest points among the points cand[:n_p] into nearest[b]; when
    every marker has one inside the gate, the Kabsch fit on them into r_fit[b], t_fit[b], rms[b] and True."""
    k_max = far.shape[1]
    full = True
    g2 = gate * gate
    for k in range(k_max):
        x = r_pred[b, 0, 0] * far[b, k, 0] + r_pred[b, 0, 1] * far[b, k, 1] + r_pred[b, 0, 2] * far[b, k, 2]
        y = r_pred[b, 1, 0] * far[b, k, 0] + r_pred[b, 1, 1] * far[b, k, 1] + r_pred[b, 1, 2] * far[b, k, 2]
        z = r_pred[b, 2, 0] * far[b, k, 0] + r_pred[b, 2, 1] * far[b, k, 1] + r_pred[b, 2, 2] * far[b, k, 2]
        x, y, z = x + p_pred[b, 0], y + p_pred[b, 1], z + p_pred[b, 2]
        best, arg = np.inf, 0
        for c in range(n_p):
            n = cand[c]
            dx, dy, dz = x - points[n, 0], y - points[n, 1], z - points[n, 2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < best:
                best, arg = d2, n
        nearest[b, k] = arg
        if k < count[b] and not best < g2:
            full = False
    if not full:
        return False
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
    cross = _proper_rotation(h, r_fit[b])
    q2 -= kn * (cq[0] * cq[0] + cq[1] * cq[1] + cq[2] * cq[2])
    rms[b] = math.sqrt(max(q2 + centred_sq[b] - 2.0 * cross, 0.0) / kn)
    for i in range(3):
        t_fit[b, i] = cq[i] - (
            r_fit[b, i, 0] * centroid[b, 0]
            + r_fit[b, i, 1] * centroid[b, 1]
            + r_fit[b, i, 2] * centroid[b, 2]
        )
    return True


@njit(**_JIT_HOLD)
def rigid_gate(points, far, centred, centroid, centred_sq, count, p, r, v, w, dt, gate, fast_rms):
    """Step 1 of `fusion.rigid` for every tracked body at once (`RigidBodyTracker._batch_gated`): the
    prediction p + v·dt, exp(ω·dt)·R of each body (B,), its markers' nearest points (N, 3) and whether every
    marker has one inside the gate, and the Kabsch fit on them with its RMS. Bodies padded to Kmax markers
    (`far` pad rows 1e9 mm away, `centred` pad rows 0; `count` (B,) markers each). Returns good (B,) (every
    marker in the gate and RMS ≤ `fast_rms`), nearest (B, Kmax), R (B, 3, 3), t (B, 3), rms (B,), p_pred
    (B, 3), r_pred (B, 3, 3)."""
    n_b, k_max = far.shape[0], far.shape[1]
    p_pred, r_pred = np.empty((n_b, 3)), np.empty((n_b, 3, 3))
    _predict_rows(p, r, v, w, dt, p_pred, r_pred)
    good = np.zeros(n_b, np.bool_)
    nearest = np.zeros((n_b, k_max), np.int64)
    r_fit = np.zeros((n_b, 3, 3))
    t_fit = np.zeros((n_b, 3))
    rms = np.full(n_b, np.inf)
    h = np.empty((3, 3))
    every = np.arange(points.shape[0])
    for b in range(n_b):
        if _gate_fit(b, points, every, every.size, far, centred, centroid, centred_sq, count, p_pred, r_pred, gate[b],
                     nearest, r_fit, t_fit, rms, h):  # fmt: skip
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


@njit(**_JIT_HOLD)
def rigid_correct(p_m, r_m, p_pred, r_pred, v, w, dt, alpha, beta, alpha_r, p_out, r_out, q_out):
    """`fusion.rigid._Track.correct` and `quat_from_matrix` for bodies (B,): the α-β update on SE(3) with the
    position residual and the rotation-vector residual log(R_m R_predᵀ) (gains (B,) each: the whole residual
    for a second sight or after coasting, the caller's), velocities v, ω (B, 3) in place when dt > 0, into
    p_out (B, 3), r_out (B, 3, 3) and the reported rotation's quaternion q_out (B, 4)."""
    rel, rr, turn = np.empty((3, 3)), np.empty(3), np.empty((3, 3))
    for b in range(p_m.shape[0]):
        _correct_row(b, p_m, r_m, p_pred, r_pred, v, w, dt[b], alpha[b], beta[b], alpha_r[b], p_out, r_out, q_out,
                     rel, rr, turn)  # fmt: skip


@njit(**_JIT)
def _correct_row(
    b, p_m, r_m, p_pred, r_pred, v, w, dt, alpha, beta, alpha_r, p_out, r_out, q_out, rel, rr, turn
):
    """Body b of `rigid_correct` (rel, rr, turn: scratch (3, 3), (3,), (3, 3))."""
    for i in range(3):
        for j in range(3):
            rel[i, j] = (
                r_m[b, i, 0] * r_pred[b, j, 0]
                + r_m[b, i, 1] * r_pred[b, j, 1]
                + r_m[b, i, 2] * r_pred[b, j, 2]
            )
    _log3(rel, rr)
    _exp3(alpha_r * rr[0], alpha_r * rr[1], alpha_r * rr[2], turn)
    for i in range(3):
        for j in range(3):
            r_out[b, i, j] = (
                turn[i, 0] * r_pred[b, 0, j] + turn[i, 1] * r_pred[b, 1, j] + turn[i, 2] * r_pred[b, 2, j]
            )
    k = beta / dt if dt > 0 else 0.0
    for i in range(3):
        rp = p_m[b, i] - p_pred[b, i]
        p_out[b, i] = p_pred[b, i] + alpha * rp
        if dt > 0:
            v[b, i] = v[b, i] + k * rp
            w[b, i] = w[b, i] + k * rr[i]
    _quat3(r_out[b], q_out[b])


@njit(**_JIT_HOLD)
def rigid_track(p_mm, cls, residual_px, ids, far, centred, centroid, centred_sq, count, st_p, st_r, st_v, st_w, st_i,
                t_ns, frame, predicted, params, t_out, q_out, v_out, w_out, rms_out, ids_out):  # fmt: skip
    """The usual frame set of `fusion.rigid.RigidBodyTracker.step` in one call (reference: its Python path,
    `_batch_gated`, `_weighted`, `_correct_quick`): every body tracked, every body's markers each on its own
    nearest point inside the gate, no point wanted by two bodies, every fit clean (RMS ≤ the fast bound). Then
    each fit is refitted weighted when its points' weights differ (`_weighted`), the SE(3) filter corrected
    (`_correct_row`) and the state updated in place; True. Otherwise False and nothing changed (the caller
    takes the body-by-body way).

    Fused rows: p_mm (N, 3), cls (N,) int8, residual_px (N,) (or (0,): no weights), ids (N,); the rows used
    are finite, neither class 0 nor `predicted`. far, centred, centroid, centred_sq, count:
    `rigid_gate`'s padded definitions. State per body (B,): p (B, 3), R (B, 3, 3), v, ω (B, 3), st_i
    (B, 5) int64 alive, coast, updates, t_ns and frame of the last fit; this frame set's t_ns and frame index.
    `params` (10,): rate Hz, gate mm, gate growth mm, max gate mm, fast RMS mm, α, β,
    α_rotation, residual floor² px², weight spread. Out: fit t (B, 3), filter quaternion (B, 4), v, ω
    (B, 3), RMS (B,), marker IDs (B, Kmax) (-1 past a body's markers)."""
    n_b, k_max = far.shape[0], far.shape[1]
    for b in range(n_b):
        if st_i[b, 0] == 0:
            return False
    n = p_mm.shape[0]
    rows = np.empty(n, np.int64)
    m = 0
    for j in range(n):
        c = cls[j]
        seen = np.isfinite(p_mm[j, 0]) and np.isfinite(p_mm[j, 1]) and np.isfinite(p_mm[j, 2])
        if seen and c != predicted and c != 0:  # noqa: PLR1714  (plain comparisons for the compiler)
            rows[m] = j
            m += 1
    if m < 3:
        return False
    points = np.empty((m, 3))
    for j in range(m):
        for i in range(3):
            points[j, i] = p_mm[rows[j], i]
    dt, gate = np.empty(n_b), np.empty(n_b)
    for b in range(n_b):
        last_ns, last_frame = st_i[b, 3], st_i[b, 4]
        dt[b] = (t_ns - last_ns) / 1e9 if t_ns > last_ns > 0 else max(frame - last_frame, 1) / params[0]
        gate[b] = min(params[1] + params[2] * st_i[b, 1], params[3])
    p_pred, r_pred = np.empty((n_b, 3)), np.empty((n_b, 3, 3))
    _predict_rows(st_p, st_r, st_v, st_w, dt, p_pred, r_pred)
    nearest = np.zeros((n_b, k_max), np.int64)
    r_fit, t_fit, rms = np.zeros((n_b, 3, 3)), np.zeros((n_b, 3)), np.full(n_b, np.inf)
    h = np.empty((3, 3))
    taken = np.zeros(m, np.bool_)
    near = np.empty(m, np.int64)
    for b in range(n_b):
        n_near = _near_body(b, points, centred, centroid, count, p_pred, r_pred, gate[b], near)
        if not _gate_fit(b, points, near, n_near, far, centred, centroid, centred_sq, count, p_pred, r_pred, gate[b],
                         nearest, r_fit, t_fit, rms, h):  # fmt: skip
            return False
        if not rms[b] <= params[4]:
            return False
        for k in range(count[b]):
            if taken[nearest[b, k]]:
                return False  # two markers on one point, or a point two bodies want: the careful way
            taken[nearest[b, k]] = True
    weighted = residual_px.shape[0] == n
    wk = np.empty(k_max)
    for b in range(n_b):
        if weighted:
            _weighted_refit(b, points, rows, residual_px, far, count, nearest, params[8], params[9], r_fit, t_fit,
                            rms, wk, h)  # fmt: skip
    p_new, r_new = np.empty((n_b, 3)), np.empty((n_b, 3, 3))
    rel, rr, turn = np.empty((3, 3)), np.empty(3), np.empty((3, 3))
    for b in range(n_b):
        first = st_i[b, 2] == 1 or st_i[b, 1] > 0  # a second sight, or back from coasting: the whole residual
        a, be, ar = (1.0, 1.0, 1.0) if first else (params[5], params[6], params[7])
        _correct_row(b, t_fit, r_fit, p_pred, r_pred, st_v, st_w, dt[b], a, be, ar, p_new, r_new, q_out, rel, rr,
                     turn)  # fmt: skip
        for i in range(3):
            st_p[b, i] = p_new[b, i]
            t_out[b, i] = t_fit[b, i]
            v_out[b, i] = st_v[b, i]
            w_out[b, i] = st_w[b, i]
            for j in range(3):
                st_r[b, i, j] = r_new[b, i, j]
        st_i[b, 1] = 0
        st_i[b, 2] += 1
        st_i[b, 3] = t_ns
        st_i[b, 4] = frame
        rms_out[b] = rms[b]
        for k in range(k_max):
            ids_out[b, k] = ids[rows[nearest[b, k]]] if k < count[b] else -1
    return True


@njit(**_JIT)
def _near_body(b, points, centred, centroid, count, p_pred, r_pred, gate, near):
    """The points (into near, in order; their count returned) within the gate of body b's predicted bounding
    sphere (centre: its centroid, radius: its farthest marker): the only ones any of its markers' gates holds,
    so the nearest inside a gate is found among them alone, as among all."""
    radius2 = 0.0
    for k in range(count[b]):
        radius2 = max(radius2, centred[b, k, 0] ** 2 + centred[b, k, 1] ** 2 + centred[b, k, 2] ** 2)
    reach = math.sqrt(radius2) + gate + 1e-6  # mm; the margin: rounding never drops a point on the edge
    c = np.empty(3)
    for i in range(3):
        c[i] = p_pred[b, i] + (
            r_pred[b, i, 0] * centroid[b, 0]
            + r_pred[b, i, 1] * centroid[b, 1]
            + r_pred[b, i, 2] * centroid[b, 2]
        )
    n = 0
    for j in range(points.shape[0]):
        dx, dy, dz = points[j, 0] - c[0], points[j, 1] - c[1], points[j, 2] - c[2]
        if dx * dx + dy * dy + dz * dz <= reach * reach:
            near[n] = j
            n += 1
    return n


@njit(**_JIT)
def _weighted_refit(
    b, points, rows, residual_px, far, count, nearest, floor2, spread, r_fit, t_fit, rms, wk, h
):
    """`fusion.rigid.RigidBodyTracker._weighted` of body b's fit: each point weighted 1 / (floor² + r²) (r its
    residual px, NaN: 0); when the weights differ by more than `spread`, the weighted Kabsch fit into r_fit[b],
    t_fit[b] and its unweighted RMS into rms[b]."""
    kn = count[b]
    lo, hi, total = np.inf, -np.inf, 0.0
    for k in range(kn):
        r = residual_px[rows[nearest[b, k]]]
        if np.isnan(r):
            r = 0.0
        wk[k] = 1.0 / (floor2 + r * r)
        lo, hi = min(lo, wk[k]), max(hi, wk[k])
    if hi <= spread * lo:
        return
    total = _sum_row(wk, kn)
    cb, cq = np.zeros(3), np.zeros(3)
    for k in range(kn):
        wk[k] = wk[k] / total
        q = points[nearest[b, k]]
        for i in range(3):
            cb[i] += wk[k] * far[b, k, i]
            cq[i] += wk[k] * q[i]
    for i in range(3):
        for j in range(3):
            h[i, j] = 0.0
    for k in range(kn):
        q = points[nearest[b, k]]
        for i in range(3):
            for j in range(3):
                h[i, j] += (far[b, k, i] - cb[i]) * ((q[j] - cq[j]) * wk[k])
    _proper_rotation(h, r_fit[b])
    for i in range(3):
        t_fit[b, i] = cq[i] - (r_fit[b, i, 0] * cb[0] + r_fit[b, i, 1] * cb[1] + r_fit[b, i, 2] * cb[2])
    d2 = 0.0
    for k in range(kn):
        q = points[nearest[b, k]]
        for i in range(3):
            x = far[b, k, 0] * r_fit[b, i, 0] + far[b, k, 1] * r_fit[b, i, 1] + far[b, k, 2] * r_fit[b, i, 2]
            e = q[i] - (x + t_fit[b, i])
            d2 += e * e
    rms[b] = math.sqrt(d2 / kn)


# -- labelling (reference: fusion.labeling.Labeller._check, _pair_costs) ---------------------------------------


@njit(**_JIT_HOLD)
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


@njit(**_JIT_HOLD)
def turn_costs(where, idx, both, near, soft, expect, tol, buf):
    """`Labeller._turn_costs`: segment markers `idx` (k,) at `where` (M, 3; NaN unlabelled) against the
    markers `near` (P,) of other segments: Σ over the stable pairs `soft` (2k, P) of min(|distance − expected| /
    tol, 3)², as labelled (`both[:k]`) and permuted (`both[k:]`); k·P ≤ 128 (`buf` (k·P,))."""
    k, n_p = idx.shape[0], near.shape[0]
    out = np.empty(2)
    for half in range(2):
        n = 0
        for i in range(k):
            a, mark = idx[i], both[half * k + i]
            for j in range(n_p):
                b = near[j]
                dx, dy, dz = where[a, 0] - where[b, 0], where[a, 1] - where[b, 1], where[a, 2] - where[b, 2]
                r = abs(math.sqrt(dx * dx + dy * dy + dz * dz) - expect[mark, b]) / tol[mark, b]
                if soft[half * k + i, j] and np.isfinite(r):
                    r = min(r, 3.0)
                    buf[n] = r * r
                else:
                    buf[n] = 0.0
                n += 1
        out[half] = _sum_row(buf, n)
    return out


# -- nview's re-identification (reference: fusion.nview.reid.ReIdentification) ------------------------------
@njit(**_JIT_HOLD)
def follow_anchors(lost, snap_of, snap_ok, snap_p, measured, last_p, x, pidx, pair_n, pair_m2, pair_mean, k_anchors,
                   min_frames, rigid_std_mm, rigid_max_mm):  # fmt: skip
    """`_follow_anchors`' carry: each lost marker (L,) moved by its `k_anchors` snapshot neighbours measured now,
    rigid partners first (distance σ ≤ `rigid_std_mm` over ≥ `min_frames`, within `rigid_max_mm` if > 0), then
    the nearest: their mean translation, turned by their Kabsch rotation on 3 or more well spread ones; x (n, 6)
    updated in place. The SVD is LAPACK's, as `mvcap.geometry.proper_rotation` (`_proper_rotation_lapack`)."""
    n = x.shape[0]
    diag = pair_n.shape[0] - 1
    key = np.empty(n)
    chosen = np.empty(max(k_anchors, 1), np.int64)
    h = np.empty((3, 3))
    r = np.empty((3, 3))
    for li in range(lost.shape[0]):
        m = lost[li]
        rec = snap_of[m]
        for j in range(n):
            if j == m or not (snap_ok[rec, j] and measured[j]):
                key[j] = np.inf
                continue
            at = pidx[m, j]
            cnt = pair_n[at]
            std = math.sqrt(pair_m2[at] / max(cnt - 1.0, 1.0))
            if not (cnt >= min_frames and at < diag):
                std = np.inf
            if rigid_max_mm > 0 and not pair_mean[at] <= rigid_max_mm:
                std = np.inf
            if std <= rigid_std_mm:
                key[j] = std
            else:
                dx, dy = snap_p[rec, j, 0] - last_p[m, 0], snap_p[rec, j, 1] - last_p[m, 1]
                dz = snap_p[rec, j, 2] - last_p[m, 2]
                key[j] = 1e6 + math.sqrt(dx * dx + dy * dy + dz * dz)
        n_sel = 0  # the k smallest keys, ascending
        for _t in range(k_anchors):
            best, best_key = -1, np.inf
            for j in range(n):
                if key[j] < best_key:
                    best, best_key = j, key[j]
            if best < 0:
                break
            chosen[n_sel] = best
            n_sel += 1
            key[best] = np.inf
        if n_sel == 0:
            continue
        w = 1.0 / n_sel
        ca = np.zeros(3)
        cb = np.zeros(3)
        for t in range(n_sel):
            j = chosen[t]
            for i in range(3):
                ca[i] += w * snap_p[rec, j, i]
                cb[i] += w * x[j, i]
        off = np.empty(3)
        for i in range(3):
            off[i] = last_p[m, i] - ca[i]
        if n_sel >= 3:
            for i in range(3):
                for k in range(3):
                    acc = 0.0
                    for t in range(n_sel):
                        j = chosen[t]
                        acc += (snap_p[rec, j, i] - ca[i]) * w * (x[j, k] - cb[k])
                    h[i, k] = acc
            sv = np.linalg.svd(h)[1]
            if sv[1] > 1e-3 * max(sv[0], 1e-9) and sv[1] > 100.0:  # well spread: a rotation is fixed
                _proper_rotation_lapack(h, r)
                turned = np.empty(3)
                for i in range(3):
                    turned[i] = r[i, 0] * off[0] + r[i, 1] * off[1] + r[i, 2] * off[2]
                off = turned
        for i in range(3):
            x[m, i] = cb[i] + off[i]


@njit(**_JIT_HOLD)
def pair_stats(x, m, pidx, pair_n, pair_mean, pair_m2):
    """`ReIdentification._pair_stats`: Welford's update of the distance statistics of every pair of the measured
    markers `m` (K,), ascending, packed at `pidx` (n, n); the same arithmetic, in place."""
    k = m.shape[0]
    for a in range(k):
        i = m[a]
        for b in range(a + 1, k):
            j = m[b]
            dx, dy, dz = x[i, 0] - x[j, 0], x[i, 1] - x[j, 1], x[i, 2] - x[j, 2]
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            at = pidx[i, j]
            cnt = pair_n[at] + 1.0
            delta = d - pair_mean[at]
            mean = pair_mean[at] + delta / cnt
            pair_m2[at] += delta * (d - mean)
            pair_mean[at] = mean
            pair_n[at] = cnt


@njit(**_JIT_HOLD)
def rigid_cost(slots, X, paired, x, alive, since_now, since, pidx, pair_n, pair_m2, pair_mean, limits, cost, n_rig,
               ok):  # fmt: skip
    """`fusion.nview.reid.ReIdentification._rigid_cost`: candidates X (K, 3) (`paired`: one per slot, X (S, 3))
    for `slots` (S,) against each slot's rigid partners measured `since` frames ago (`since_now` (n,)): Σ
    min(z², cap) over them, z = (|X − partner| − d̄)/σ with σ² + floor², plus the missing partners' cost, into
    `cost` (S, K); the partner count into `n_rig` (S,); median z² ≤ 9 into `ok` (S, K). `limits`: frames a pair
    needs, rigid σ, longest rigid pair (0 = none), floor², z² cap, missing cost, anchors. n ≤ 128 (the sum's
    order is NumPy's: the same bits)."""
    min_frames, rigid_std, rigid_max, floor2, cap, missing, anchors = limits
    n = x.shape[0]
    n_k = 1 if paired else X.shape[0]
    diag = pair_n.shape[0] - 1
    std = np.empty(n)
    mean = np.empty(n)
    part = np.empty(n, np.bool_)
    row = np.empty(n)
    vals = np.empty(n)
    for si in range(slots.shape[0]):
        s = slots[si]
        nr = 0
        for j in range(n):
            at = pidx[s, j]
            cnt = pair_n[at]
            sd = math.sqrt(pair_m2[at] / max(cnt - 1.0, 1.0))
            if not (cnt >= min_frames and at < diag):
                sd = np.inf
            mu = pair_mean[at]
            if rigid_max > 0 and not mu <= rigid_max:
                sd = np.inf
            std[j], mean[j] = sd, mu
            part[j] = sd <= rigid_std and alive[j] and since_now[j] == since
            if part[j]:
                nr += 1
        n_rig[si] = nr
        for k in range(n_k):
            c = si if paired else k
            nv = 0
            for j in range(n):
                if nr == 0:
                    row[j] = 0.0  # no partner: no cost, no objection
                    vals[nv] = 0.0
                    nv += 1
                elif part[j]:
                    dx, dy, dz = X[c, 0] - x[j, 0], X[c, 1] - x[j, 1], X[c, 2] - x[j, 2]
                    e = math.sqrt(dx * dx + dy * dy + dz * dz) - mean[j]
                    z2 = min(e * e / (std[j] * std[j] + floor2), cap)
                    row[j] = z2
                    vals[nv] = z2
                    nv += 1
                else:
                    row[j] = 0.0  # NaN in the reference, which `nansum` counts as 0
            cost[si, k] = _sum_row(row, n) + missing * max(anchors - nr, 0)
            v = np.sort(vals[:nv])
            ok[si, k] = nv > 0 and (v[(nv - 1) // 2] + v[nv // 2]) / 2 <= 9.0
    return cost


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


@njit(**_JIT_HOLD)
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
        now[c], swapped[c] = _as_is_and_swapped(a, cand[c], where, lab, n_lab, (expect, tol, rigid), k, buf)
    return now, swapped


@njit(**_JIT)
def _as_is_and_swapped(a, b, where, lab, n_lab, tables, k, buf):
    """The costs of tracks a and b as labelled (a as a, b as b) and swapped, against the labelled markers
    lab[:n_lab] but a and b (`k`, `buf` (M,): scratch)."""
    expect, tol, rigid = tables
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
    return aa + bb, ab + ba


@njit(**_JIT)
def _median_sorted(v):
    """`fusion.labeling._median` of a sorted 1-D array (n ≥ 1)."""
    n = v.shape[0]
    return v[n // 2] if n % 2 else (v[n // 2 - 1] + v[n // 2]) / 2.0


@njit(**_JIT_HOLD)
def label_tables(seg_scale, seg_of, rel, d_mm, hard, sd_term, soft_rel, edge_a, edge_b, tables):
    """`Labeller._refresh` (with `_scale_of`): each marker's scale (its segment's, else the median of those
    known, else 1) and extra relative tolerance (0 with its own, else 0.03 with any known, else `rel[3]`);
    then every pair's expected distance `tables[0]` (M, M) = mean scale × learned, tolerance `tables[1]` (M, M)
    = `rel[2]` (mm) + grow × (`sd_term` + (`rel[0]` + the larger extra + `soft_rel`) × learned), grow the
    pair's scale ≥ 1 inside a segment when `rel[1]` else 1; and per edge (E,) `tables[2]` its expected
    distance and `tables[3]` its gate (1.5 × tolerance)."""
    expect, tol, edge_expect, edge_gate = tables
    m = seg_of.shape[0]
    n_seg = seg_scale.shape[0]
    known = np.empty(n_seg)
    n_known = 0
    for g in range(n_seg):
        if np.isfinite(seg_scale[g]):
            known[n_known] = seg_scale[g]
            n_known += 1
    default = _median_sorted(np.sort(known[:n_known])) if n_known else 1.0
    s, e = np.empty(m), np.empty(m)
    for i in range(m):
        own = seg_scale[seg_of[i]] if seg_of[i] >= 0 else np.nan
        if np.isfinite(own):
            s[i], e[i] = own, 0.0
        else:
            s[i], e[i] = default, (0.03 if n_known else rel[3])
    for i in range(m):
        for j in range(m):
            pair_scale = 0.5 * (s[i] + s[j])
            expect[i, j] = pair_scale * d_mm[i, j]
            r = (rel[0] + max(e[i], e[j])) + soft_rel[i, j]
            grow = max(pair_scale, 1.0) if rel[1] > 0.0 and hard[i, j] else 1.0
            tol[i, j] = rel[2] + grow * (sd_term[i, j] + r * d_mm[i, j])
    for k in range(edge_a.shape[0]):
        edge_expect[k] = expect[edge_a[k], edge_b[k]]
        edge_gate[k] = 1.5 * tol[edge_a[k], edge_b[k]]


@njit(**_JIT_HOLD)
def label_scales(where, a, b, expect, tol, d_mm, seg_of, seg_scale):
    """`Labeller._update_scales`: per segment, the median ratio measured / learned of its pairs a–b (P,) between
    the labelled `where` (M, 3; NaN none) that keep their tolerance; `seg_scale` (S,) smoothed to it in place
    (0.7 old + 0.3 new; the new alone where unknown)."""
    n_p = a.shape[0]
    group = np.empty(n_p, np.int64)
    ratio = np.empty(n_p)
    n_good = 0
    for k in range(n_p):
        i, j = a[k], b[k]
        dx, dy, dz = where[i, 0] - where[j, 0], where[i, 1] - where[j, 1], where[i, 2] - where[j, 2]
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        if abs(dist - expect[i, j]) <= tol[i, j]:  # (NaN: False)
            group[n_good] = seg_of[i]
            ratio[n_good] = dist / d_mm[i, j]
            n_good += 1
    buf = np.empty(n_good)
    for g in range(seg_scale.shape[0]):
        n = 0
        for k in range(n_good):
            if group[k] == g:
                buf[n] = ratio[k]
                n += 1
        if n:
            median = _median_sorted(np.sort(buf[:n]))
            old = seg_scale[g]
            seg_scale[g] = 0.7 * old + 0.3 * median if np.isfinite(old) else median


@njit(**_JIT_HOLD)
def label_predict(template, base, q, triples, gate_mm, ambiguous, mapping, scale, close):
    """`fusion.labeling._predict`: per base-triangle match t (T, 3 track rows), the similarity fit of the
    template's base (3 of its k markers) onto it (proper rotation, Umeyama's scale) and the track of `q` (U, 3)
    nearest each predicted marker within `gate_mm` · scale (none, -1, when a second is not `ambiguous` · the
    gate further), as `mapping` (T, k), `scale` (T,) and `close` (T, k): a track within twice the gate. One
    track per marker: a track taken twice in a placement is no match for either (the base markers kept)."""
    k, n_u, n_t = template.shape[0], q.shape[0], triples.shape[0]
    cs = np.zeros(3)
    for m in range(3):
        for i in range(3):
            cs[i] += template[base[m], i]
    for i in range(3):
        cs[i] /= 3.0
    a = np.empty((3, 3))
    a2 = 0.0
    for m in range(3):
        for i in range(3):
            a[m, i] = template[base[m], i] - cs[i]
            a2 += a[m, i] * a[m, i]
    a2 = max(a2, 1e-12)
    h = np.empty((3, 3))
    r = np.empty((3, 3))
    cd = np.empty(3)
    tr = np.empty(3)
    pred = np.empty(3)
    for t in range(n_t):
        for i in range(3):
            cd[i] = (q[triples[t, 0], i] + q[triples[t, 1], i] + q[triples[t, 2], i]) / 3.0
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for m in range(3):
                    acc += a[m, i] * (q[triples[t, m], j] - cd[j])
                h[i, j] = acc
        sc = _proper_rotation(h, r) / a2
        scale[t] = sc
        for i in range(3):
            tr[i] = cd[i] - sc * (r[i, 0] * cs[0] + r[i, 1] * cs[1] + r[i, 2] * cs[2])
        gate, wide, apart = gate_mm * sc, (2.0 * gate_mm) * sc, (ambiguous * gate_mm) * sc  # (NumPy's order)
        orig = mapping[t]
        for m in range(k):
            for i in range(3):
                pred[i] = (
                    sc * (r[i, 0] * template[m, 0] + r[i, 1] * template[m, 1] + r[i, 2] * template[m, 2])
                    + tr[i]
                )
            best, second, near = np.inf, np.inf, -1
            for u in range(n_u):
                dx, dy, dz = pred[0] - q[u, 0], pred[1] - q[u, 1], pred[2] - q[u, 2]
                d = math.sqrt(dx * dx + dy * dy + dz * dz)
                if d < best:
                    best, second, near = d, best, u
                elif d < second:
                    second = d
            ok = best < gate
            if ambiguous > 0 and n_u > 1:
                ok = ok and second >= best + apart
            orig[m] = near if ok else -1
            close[t, m] = best < wide
        for m in range(3):
            orig[base[m]] = triples[t, m]
        dup = np.zeros(k, np.bool_)
        for m in range(k):  # one track per marker (the base markers kept)
            if orig[m] >= 0:
                for j in range(k):
                    if j != m and orig[j] == orig[m]:
                        dup[m] = True
        for b in range(3):
            dup[base[b]] = False
        for m in range(k):
            if dup[m]:
                mapping[t, m] = -1


@njit(**_JIT_HOLD)
def label_swaps(where, bad, near, expect, tol, rigid, gain, ratio, pairs):
    """`Labeller._swap`'s loop: each marker of `bad` (ascending) not yet exchanged is tried against the seen
    markers (finite `where` rows) `near` it (M, M), ascending, not yet exchanged; the first whose tracks cost
    (`pair_costs`) far less swapped (now − swapped > `gain` and swapped < `ratio` · now) is exchanged with it
    (in a copy of `where` (M, 3): the later pairs are costed on the exchanged rows). The exchanges (a, b) in
    order go to `pairs` (M, 2); returns how many."""
    where = where.copy()
    m = where.shape[0]
    seen = np.empty(m, np.bool_)
    lab = np.empty(m, np.int64)
    n_lab = 0
    for j in range(m):
        seen[j] = np.isfinite(where[j, 0]) and np.isfinite(where[j, 1]) and np.isfinite(where[j, 2])
        if seen[j]:
            lab[n_lab] = j
            n_lab += 1
    done = np.zeros(m, np.bool_)
    k = np.empty(m, np.int64)
    buf = np.empty(m)
    n_pairs = 0
    for i in range(bad.shape[0]):
        a = bad[i]
        if done[a]:
            continue
        for b in range(m):
            if not (near[a, b] and seen[b]) or done[b]:
                continue
            now, swapped = _as_is_and_swapped(a, b, where, lab, n_lab, (expect, tol, rigid), k, buf)
            if now - swapped > gain and swapped < ratio * now:
                for c in range(3):
                    where[a, c], where[b, c] = where[b, c], where[a, c]
                done[a] = True
                done[b] = True
                pairs[n_pairs, 0] = a
                pairs[n_pairs, 1] = b
                n_pairs += 1
                break
    return n_pairs
