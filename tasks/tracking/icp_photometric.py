"""Numba kernel of the ICP tracker's optional photometric term (``ICPParams.photometric_weight``):
per-row sums of its Gauss-Newton normal equations, in the row layout of ``tasks.tracking.icp_kernels``
(whose conventions hold here too), for ``tasks.tracking.icp_registration`` to add to the
point-to-plane ones.

The per-pixel work is split into helpers that numba inlines into the parallel kernel
(``inline="always"``: at numba's IR level, before the prange is made a parallel loop), so they are
compiled with the kernel's own flags (``PAR_OPTS``), the 27 sums stay in registers and the
floating-point operations are those of the single loop they were split from, in the same order.
"""

from __future__ import annotations

from numba import njit, prange

from tasks.tracking.icp_kernels import NSUM, PAR_OPTS

_INLINED = dict(PAR_OPTS, inline="always")

# What _pixel_pair found for a source pixel: no depth there; tried (valid source depth) but it
# lands outside the reference or on no reference depth; overlapping, but rejected (occluded or a
# flat reference gradient); a pair.
_NO_DEPTH, _TRIED, _OVERLAP, _PAIR = 0, 1, 2, 3


@njit(**_INLINED)
def _bilinear(img, iu, iv, w00, w01, w10, w11):
    """``img`` at (iu + au, iv + av) from the weights of the four neighbours."""
    return w00 * img[iv, iu] + w01 * img[iv, iu + 1] + w10 * img[iv + 1, iu] + w11 * img[iv + 1, iu + 1]


@njit(**_INLINED)
def _pixel_pair(srcV, srcI, refV, refI, refGx, refGy, fx, fy, cx, cy, pose, max_depth_diff, g2min, v, u):
    """(what was found, j0..j5, r) for source pixel (v, u) moved by ``pose`` (the 12 entries of the
    3x4 source -> reference transform, row-major): the Jacobian j and residual r when a pair."""
    r00, r01, r02, t0, r10, r11, r12, t1, r20, r21, r22, t2 = pose
    H, W = refI.shape
    pz = srcV[v, u, 2]
    if pz <= 0.0:
        return _NO_DEPTH, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    px = srcV[v, u, 0]
    py = srcV[v, u, 1]
    qx = r00 * px + r01 * py + r02 * pz + t0
    qy = r10 * px + r11 * py + r12 * pz + t1
    qz = r20 * px + r21 * py + r22 * pz + t2
    if qz <= 1e-6:
        return _TRIED, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    iz = 1.0 / qz
    fu = fx * qx * iz + cx
    fv = fy * qy * iz + cy
    if fu < 0.0 or fv < 0.0 or fu >= W - 1 or fv >= H - 1:
        return _TRIED, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    iu = int(fu)
    iv = int(fv)
    au = fu - iu
    av = fv - iv
    nu = int(fu + 0.5)
    nv = int(fv + 0.5)
    zr = refV[nv, nu, 2]
    if zr <= 0.0:
        return _TRIED, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    if abs(zr - qz) > max_depth_diff:
        return _OVERLAP, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    w00 = (1.0 - au) * (1.0 - av)
    w01 = au * (1.0 - av)
    w10 = (1.0 - au) * av
    w11 = au * av
    ir = _bilinear(refI, iu, iv, w00, w01, w10, w11)
    gx = _bilinear(refGx, iu, iv, w00, w01, w10, w11)
    gy = _bilinear(refGy, iu, iv, w00, w01, w10, w11)
    if gx * gx + gy * gy < g2min:
        return _OVERLAP, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    r = ir - srcI[v, u]
    # d r / d q = grad . d pi / d q
    dx = gx * fx * iz
    dy = gy * fy * iz
    dz = -(dx * qx + dy * qy) * iz
    return _PAIR, dx, dy, dz, qy * dz - qz * dy, qz * dx - qx * dz, qx * dy - qy * dx, r


@njit(**_INLINED)
def _store_row(out, sums):
    """The row's sums (a tuple in the column layout of ``icp_kernels``) into its row of the output."""
    for c in range(NSUM):
        out[c] = sums[c]


@njit(parallel=True, **PAR_OPTS)
def photometric_normal_equations(
    srcV, srcI, refV, refI, refGx, refGy, fx, fy, cx, cy, T, max_depth_diff, huber, min_gradient, stride, rows_out
):
    """Per-row sums of the photometric normal equations for ``T`` (source -> reference 4x4).

    Residual r = I_ref(pi(q)) - I_src(p), bilinear in the reference, with q = T p and pi the
    projection; Jacobian for the left update xi = (translation, rotation): grad I_ref . d pi / d q
    . [I | -[q]x]. Occluded or disoccluded pairs (reference depth at the nearest pixel more than
    ``max_depth_diff`` from q_z) and pixels with a reference gradient below ``min_gradient`` are
    skipped. Huber weight on r with threshold ``huber`` (intensity units, [0, 1]).
    """
    hs, ws = srcV.shape[0], srcV.shape[1]
    pose = (T[0, 0], T[0, 1], T[0, 2], T[0, 3], T[1, 0], T[1, 1], T[1, 2], T[1, 3],
            T[2, 0], T[2, 1], T[2, 2], T[2, 3])  # fmt: skip
    nrows = rows_out.shape[0]
    g2min = min_gradient * min_gradient
    for row in prange(nrows):
        h00 = h01 = h02 = h03 = h04 = h05 = h11 = h12 = h13 = h14 = h15 = 0.0
        h22 = h23 = h24 = h25 = h33 = h34 = h35 = h44 = h45 = h55 = 0.0
        g0 = g1 = g2 = g3 = g4 = g5 = 0.0
        swrr = nin = sw = ntried = srr = nover = 0.0
        v = row * stride
        if v < hs:
            for u in range(0, ws, stride):
                found, j0, j1, j2, j3, j4, j5, r = _pixel_pair(
                    srcV, srcI, refV, refI, refGx, refGy, fx, fy, cx, cy, pose, max_depth_diff, g2min, v, u
                )
                if found == _NO_DEPTH:
                    continue
                ntried += 1.0
                if found == _TRIED:
                    continue
                nover += 1.0
                if found == _OVERLAP:
                    continue
                w = 1.0
                ar = abs(r)
                if ar > huber:
                    w = huber / ar
                wj0 = w * j0
                wj1 = w * j1
                wj2 = w * j2
                wj3 = w * j3
                wj4 = w * j4
                wj5 = w * j5
                h00 += wj0 * j0; h01 += wj0 * j1; h02 += wj0 * j2; h03 += wj0 * j3; h04 += wj0 * j4; h05 += wj0 * j5
                h11 += wj1 * j1; h12 += wj1 * j2; h13 += wj1 * j3; h14 += wj1 * j4; h15 += wj1 * j5
                h22 += wj2 * j2; h23 += wj2 * j3; h24 += wj2 * j4; h25 += wj2 * j5
                h33 += wj3 * j3; h34 += wj3 * j4; h35 += wj3 * j5
                h44 += wj4 * j4; h45 += wj4 * j5
                h55 += wj5 * j5
                g0 += wj0 * r; g1 += wj1 * r; g2 += wj2 * r; g3 += wj3 * r; g4 += wj4 * r; g5 += wj5 * r
                swrr += w * r * r; nin += 1.0; sw += w; srr += r * r
        _store_row(rows_out[row], (h00, h01, h02, h03, h04, h05, h11, h12, h13, h14, h15, h22, h23, h24, h25,
                                   h33, h34, h35, h44, h45, h55, g0, g1, g2, g3, g4, g5,
                                   swrr, nin, sw, ntried, srr, nover))  # fmt: skip
