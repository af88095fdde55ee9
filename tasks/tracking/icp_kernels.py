"""Numba kernels of the ICP tracker (``tasks.tracking.icp_tracker``): per-row sums of the Gauss-Newton
normal equations of point-to-plane ICP, a whole Gauss-Newton level in one call, and the small
6x6 / SE(3) helpers of the registration. The optional photometric term's kernel is in
``tasks.tracking.icp_photometric``; the kernels that build the frame pyramid are in
``tasks.tracking.icp_frames``.

Conventions: ``tasks.geometry.camera`` (pixel centres at integer coordinates, z-depth in metres, 0 =
invalid). Vertex maps are (H, W, 3) float32 camera-frame points with z = 0 where invalid; normal
maps are (H, W, 3) float32 unit normals facing the camera, (0, 0, 0) where invalid. Kernels never
use NaN as a marker: they are compiled with ``fastmath``, which may assume there is none.

The normal-equation kernels write one row of partial sums per image row (``rows_out``, shape
(H, NSUM)): each row is summed by one thread, so the parallel loop needs no reduction and the
result does not depend on the thread count. Column layout: 0-20 the upper triangle of the 6x6
``J^T W J`` (row-major), 21-26 ``J^T W r``, 27 ``sum w r^2``, 28 number of inliers, 29 ``sum w``,
30 number of source pixels tried (valid vertex), 31 ``sum r^2`` of inliers, 32 number of source
pixels that land on a valid reference pixel (the overlap, before the residual gates). Sums are
kept in scalars, not an array: the accumulation then stays in registers.

Compilation: the first call of each kernel compiles it (all of them: ~8-20 s on 2 cores); after
that they load from the on-disk cache (``cache=True``, ~0.1 s each; where it lives:
``tasks/__init__.py``). ``warm_up`` compiles (or loads) them on tiny inputs before a timed loop.

Fast-math and the cache (numba 0.68): a ``parallel=True`` kernel compiled with ``fastmath=True``
gives other bits when freshly compiled than when loaded from the cache (the prange body's
fast-math code in the fresh process, not in the cached object): poses moved by ~5e-9 between a
cold and a warm run, and mesh vertices with them. The parallel kernels therefore get only the
flags that cannot change a finite result (``PAR_OPTS``: no NaN, no inf; no reassociation, FMA
contraction or reciprocal), and cold and warm runs give the same bytes
(``tests/test_numba_cache.py``). The serial kernels keep full fast-math: fresh and cached code
agree there, and their reductions (``_sum_row``) vectorise only with reassociation; without any
fast-math the tracker took ~20% more CPU per frame, with these flags about the same.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

NSUM = 33
OPTS = dict(cache=True, fastmath=True, nogil=True)  # the serial kernels of the tracker
# The parallel ones: no flag that changes a finite result, so fresh and cached code agree (above).
PAR_OPTS = dict(cache=True, fastmath={"nnan", "ninf"}, nogil=True)


@njit(parallel=True, **PAR_OPTS)
def icp_normal_equations(
    srcV, srcN, n_shift, refV, refN, fx, fy, cx, cy, T, max_dist, min_normal_cos, huber, weight_power, stride, rows_out
):
    """Per-row sums of the point-to-plane normal equations for ``T`` (source -> reference 4x4).

    Source pixel p (every ``stride``-th row and column) maps to q = T p, which is projected into
    the reference and paired with the reference vertex v and normal n at the nearest pixel
    (projective data association). Residual r = n . (q - v); Jacobian for the left update
    T <- exp(xi) T, xi = (translation, rotation): J = (n, q x n). Pairs are rejected when |r| >
    ``max_dist`` or when the rotated source normal and n differ by more than ``acos(
    min_normal_cos)``; the source normal of pixel (v, u) is ``srcN[v >> n_shift, u >> n_shift]``,
    so a coarser level's normals can stand in (they cost a quarter). Weight: Huber(r, ``huber``)
    times (1 / z)^``weight_power`` (z of the source point: depth noise grows with z).

    Two passes per row: the pairs' Jacobians, weights and residuals are gathered into a row
    buffer first, then summed by ``_sum_row`` in a loop without branches, which the compiler
    vectorises (~20% of the kernel's time at 160x120).
    """
    ws = srcV.shape[1]
    nrows = rows_out.shape[0]
    # Rows in blocks of 8 with one buffer each (per pair: J (6), weight, residual): at 40x30 an
    # allocation per row cost a quarter of the kernel.
    for block in prange((nrows + 7) // 8):
        J = np.empty((8, (ws + stride - 1) // stride))
        for row in range(8 * block, min(8 * block + 8, nrows)):
            _row_pairs(srcV, srcN, n_shift, refV, refN, fx, fy, cx, cy, T, max_dist, min_normal_cos, huber,
                       weight_power, stride, row, J, rows_out[row])


@njit(**OPTS)
def _row_pairs(srcV, srcN, n_shift, refV, refN, fx, fy, cx, cy, T, max_dist, min_normal_cos, huber, weight_power,
               stride, row, J, out):
    """``icp_normal_equations`` for one row: its pairs into ``J``, their sums into ``out``."""
    H, W = refV.shape[0], refV.shape[1]
    hs, ws = srcV.shape[0], srcV.shape[1]
    hn, wn = srcN.shape[0], srcN.shape[1]
    r00, r01, r02, t0 = T[0, 0], T[0, 1], T[0, 2], T[0, 3]
    r10, r11, r12, t1 = T[1, 0], T[1, 1], T[1, 2], T[1, 3]
    r20, r21, r22, t2 = T[2, 0], T[2, 1], T[2, 2], T[2, 3]
    k = 0
    ntried = nover = 0.0
    v = row * stride
    if v >= hs:  # a row beyond the source (a stride that does not divide its height)
        for c in range(NSUM):
            out[c] = 0.0
        return
    for u in range(0, ws, stride):
        pz = srcV[v, u, 2]
        if pz <= 0.0:
            continue
        ntried += 1.0
        px = srcV[v, u, 0]
        py = srcV[v, u, 1]
        qx = r00 * px + r01 * py + r02 * pz + t0
        qy = r10 * px + r11 * py + r12 * pz + t1
        qz = r20 * px + r21 * py + r22 * pz + t2
        if qz <= 1e-6:
            continue
        iz = 1.0 / qz
        fu = fx * qx * iz + cx + 0.5
        fv = fy * qy * iz + cy + 0.5
        if fu < 0.0 or fv < 0.0 or fu >= W or fv >= H:
            continue
        iu = int(fu)
        iv = int(fv)
        nx = refN[iv, iu, 0]
        ny = refN[iv, iu, 1]
        nz = refN[iv, iu, 2]
        if nx == 0.0 and ny == 0.0 and nz == 0.0:
            continue
        nover += 1.0
        r = nx * (qx - refV[iv, iu, 0]) + ny * (qy - refV[iv, iu, 1]) + nz * (qz - refV[iv, iu, 2])
        if abs(r) > max_dist:
            continue
        if min_normal_cos > -1.0:
            nv_ = min(v >> n_shift, hn - 1)
            nu_ = min(u >> n_shift, wn - 1)
            sx = srcN[nv_, nu_, 0]
            sy = srcN[nv_, nu_, 1]
            sz = srcN[nv_, nu_, 2]
            if sx == 0.0 and sy == 0.0 and sz == 0.0:
                continue
            c = nx * (r00 * sx + r01 * sy + r02 * sz) + ny * (r10 * sx + r11 * sy + r12 * sz) + nz * (
                r20 * sx + r21 * sy + r22 * sz
            )
            if c < min_normal_cos:
                continue
        w = 1.0
        ar = abs(r)
        if ar > huber:
            w = huber / ar
        if weight_power == 2.0:  # the default; pow() would cost as much as the rest
            w /= pz * pz
        elif weight_power != 0.0:
            w *= pz ** (-weight_power)
        J[0, k] = nx
        J[1, k] = ny
        J[2, k] = nz
        J[3, k] = qy * nz - qz * ny
        J[4, k] = qz * nx - qx * nz
        J[5, k] = qx * ny - qy * nx
        J[6, k] = w
        J[7, k] = r
        k += 1
    _sum_row(J, k, out)
    out[30] = ntried
    out[32] = nover


@njit(**OPTS)
def _sum_row(J, k, out):
    """The row sums (columns 0-29 and 31 of the layout above) of the first ``k`` pairs of ``J``
    (rows j0..j5, weight, residual)."""
    h00 = h01 = h02 = h03 = h04 = h05 = h11 = h12 = h13 = h14 = h15 = 0.0
    h22 = h23 = h24 = h25 = h33 = h34 = h35 = h44 = h45 = h55 = 0.0
    g0 = g1 = g2 = g3 = g4 = g5 = 0.0
    swrr = sw = srr = 0.0
    j0, j1, j2, j3, j4, j5, w, r = J[0], J[1], J[2], J[3], J[4], J[5], J[6], J[7]
    for i in range(k):
        ri = r[i]
        wj0 = w[i] * j0[i]
        wj1 = w[i] * j1[i]
        wj2 = w[i] * j2[i]
        wj3 = w[i] * j3[i]
        wj4 = w[i] * j4[i]
        wj5 = w[i] * j5[i]
        h00 += wj0 * j0[i]; h01 += wj0 * j1[i]; h02 += wj0 * j2[i]
        h03 += wj0 * j3[i]; h04 += wj0 * j4[i]; h05 += wj0 * j5[i]
        h11 += wj1 * j1[i]; h12 += wj1 * j2[i]; h13 += wj1 * j3[i]; h14 += wj1 * j4[i]; h15 += wj1 * j5[i]
        h22 += wj2 * j2[i]; h23 += wj2 * j3[i]; h24 += wj2 * j4[i]; h25 += wj2 * j5[i]
        h33 += wj3 * j3[i]; h34 += wj3 * j4[i]; h35 += wj3 * j5[i]
        h44 += wj4 * j4[i]; h45 += wj4 * j5[i]
        h55 += wj5 * j5[i]
        g0 += wj0 * ri; g1 += wj1 * ri; g2 += wj2 * ri; g3 += wj3 * ri; g4 += wj4 * ri; g5 += wj5 * ri
        swrr += w[i] * ri * ri; sw += w[i]; srr += ri * ri
    out[0] = h00
    out[1] = h01
    out[2] = h02
    out[3] = h03
    out[4] = h04
    out[5] = h05
    out[6] = h11
    out[7] = h12
    out[8] = h13
    out[9] = h14
    out[10] = h15
    out[11] = h22
    out[12] = h23
    out[13] = h24
    out[14] = h25
    out[15] = h33
    out[16] = h34
    out[17] = h35
    out[18] = h44
    out[19] = h45
    out[20] = h55
    out[21] = g0
    out[22] = g1
    out[23] = g2
    out[24] = g3
    out[25] = g4
    out[26] = g5
    out[27] = swrr
    out[28] = float(k)
    out[29] = sw
    out[31] = srr


@njit(**OPTS)
def unpack_normal_equations(rows):
    """(H 6x6, g (6,), stats (6,)) from the per-row sums: stats = (sum w r^2, inliers, sum w,
    source pixels tried, sum r^2, overlap count)."""
    s = np.zeros(NSUM)
    for i in range(rows.shape[0]):
        for k in range(NSUM):
            s[k] += rows[i, k]
    Hm = np.empty((6, 6))
    k = 0
    for a in range(6):
        for b in range(a, 6):
            Hm[a, b] = s[k]
            Hm[b, a] = s[k]
            k += 1
    g = s[21:27].copy()
    stats = np.empty(6)
    stats[5] = s[32]
    stats[0] = s[27]
    stats[1] = s[28]
    stats[2] = s[29]
    stats[3] = s[30]
    stats[4] = s[31]
    return Hm, g, stats


@njit(**OPTS)
def se3_exp_left(xi, T):
    """exp(xi) @ T for a twist xi = (translation, rotation) (the left update of the kernels), the
    same formula as ``tasks.tracking.icp_registration.se3_exp``."""
    vx, vy, vz, wx, wy, wz = xi[0], xi[1], xi[2], xi[3], xi[4], xi[5]
    th2 = wx * wx + wy * wy + wz * wz
    th = np.sqrt(th2)
    if th < 1e-10:
        A, B, C = 1.0, 0.5, 1.0 / 6.0
    else:
        A = np.sin(th) / th
        B = (1.0 - np.cos(th)) / th2
        C = (th - np.sin(th)) / (th2 * th)
    W = np.zeros((3, 3))
    W[0, 1], W[0, 2], W[1, 0], W[1, 2], W[2, 0], W[2, 1] = -wz, wy, wz, -wx, -wy, wx
    W2 = W @ W
    E = np.eye(4)
    v = np.array([vx, vy, vz])
    for a in range(3):
        for b in range(3):
            E[a, b] += A * W[a, b] + B * W2[a, b]
        E[a, 3] = v[a] + B * (W[a, 0] * v[0] + W[a, 1] * v[1] + W[a, 2] * v[2]) + C * (
            W2[a, 0] * v[0] + W2[a, 1] * v[1] + W2[a, 2] * v[2]
        )
    return E @ T


@njit(**OPTS)
def solve_spd6(A, b):
    """x with A x = b for a symmetric positive definite 6x6 A by Cholesky; (x, False) when A is
    not positive definite (or not finite)."""
    L = np.zeros((6, 6))
    for i in range(6):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:  # also catches NaN
                    return np.zeros(6), False
                L[i, i] = np.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    y = np.zeros(6)
    for i in range(6):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    x = np.zeros(6)
    for i in range(5, -1, -1):
        s = y[i]
        for k in range(i + 1, 6):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x, True


@njit(**OPTS)
def icp_gauss_newton(
    srcV, srcN, n_shift, refV, refN, fx, fy, cx, cy, T, max_dist, min_normal_cos, huber, weight_power, stride,
    rows_out, iterations, eps, min_pairs
):
    """Up to ``iterations`` Gauss-Newton steps of point-to-plane ICP at one pyramid level, all in
    compiled code (the Python loop around ``icp_normal_equations`` cost ~0.1 ms per step): per
    step the normal equations at ``T`` (``icp_normal_equations``), the damped solve
    ``(H + (1e-9 tr H + 1e-12) I) xi = -g`` and ``T <- exp(xi) T``; stops once max |xi| < ``eps``.

    Returns (T, H, g, stats, steps, status): H, g and stats (``unpack_normal_equations``) of the
    last step's linearisation; status 0 = ok, 1 = fewer than ``min_pairs`` ICP pairs (T is the
    transform where that happened), 2 = the normal equations are singular."""
    Hm = np.zeros((6, 6))
    g = np.zeros(6)
    stats = np.zeros(6)
    T = T.copy()
    steps = 0
    for it in range(iterations):
        icp_normal_equations(
            srcV, srcN, n_shift, refV, refN, fx, fy, cx, cy, T, max_dist, min_normal_cos, huber, weight_power,
            stride, rows_out,
        )
        Hm, g, stats = unpack_normal_equations(rows_out)
        steps += 1
        if stats[1] < min_pairs:
            return T, Hm, g, stats, steps, 1
        tr = 0.0
        for a in range(6):
            tr += Hm[a, a]
        A = Hm.copy()
        for a in range(6):
            A[a, a] += 1e-9 * tr + 1e-12
        xi, ok = solve_spd6(A, -g)
        if not ok:
            return T, Hm, g, stats, steps, 2
        T = se3_exp_left(xi, T)
        m = 0.0
        for a in range(6):
            m = max(m, abs(xi[a]))
        if m < eps:
            break
    return T, Hm, g, stats, steps, 0


# Small per-frame helpers of the tracker in compiled code: each is a few numpy calls on 3x3 to
# 6x6 arrays in Python, and numpy's per-call overhead (~1-3 us each here) made them 5-10x slower.
@njit(**OPTS)
def se3_inverse(T):
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    for a in range(3):
        for b in range(3):
            out[a, b] = T[b, a]
    for a in range(3):
        out[a, 3] = -(T[0, a] * T[0, 3] + T[1, a] * T[1, 3] + T[2, a] * T[2, 3])
    return out


@njit(**OPTS)
def orthonormalized(T):
    """T with its rotation block made orthonormal again by one Bjorck step R (3 I - R^T R) / 2:
    a product of exact SE(3) exponentials is off by ~1e-15, which one step removes (the nearest
    rotation, as an SVD would give)."""
    R = T[:3, :3].copy()
    M = 1.5 * np.eye(3) - 0.5 * (R.T @ R)
    out = T.copy()
    out[:3, :3] = R @ M
    return out


@njit(**OPTS)
def conditioning(Hm, mean_z):
    """min / max eigenvalue of the 6x6 Hessian with the rotation block scaled by ``mean_z``
    (metres; so both blocks are in metres), 0 when the largest is not positive."""
    D = np.array([1.0, 1.0, 1.0, 1.0 / mean_z, 1.0 / mean_z, 1.0 / mean_z])
    A = np.empty((6, 6))
    for a in range(6):
        for b in range(6):
            A[a, b] = Hm[a, b] * D[a] * D[b]
    ev = np.linalg.eigvalsh(A)
    return ev[0] / ev[-1] if ev[-1] > 0 else 0.0

