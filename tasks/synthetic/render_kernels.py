"""Compiled per-pixel passes of the synthetic renderer (numba, ``nogil``, ``cache=True``; where
the cache lives: ``tasks/__init__.py``).

They compute exactly what the NumPy expressions they replaced computed, bit for bit: the same
float32 operations in the same order (NumPy 2 casts a Python float to float32 against a float32
array, so every such constant is an explicit ``np.float32`` here), without fastmath (no fused
multiply-adds, no reassociation). ``tests/test_synthetic.py`` pins the frames' bytes.

Serial kernels over a range of pixels, so that the renderer can split a frame across its own
threads: numba's parallel threading layers do not allow concurrent launches from several
threads (a batch of scenes on threads).
"""

from __future__ import annotations

import numpy as np
from numba import njit

OPTS = dict(cache=True, nogil=True, error_model="numpy")


@njit(**OPTS)
def shade_pixels(a, b, prim, t_hit, bary, face_attr, face_mat, face_label, face_inst, face_ir, none_face,
                 base, delta, tex_offset, half_amount, texels_per_m, flat, tex_mask, row,
                 tint, noise, noise_scale, color, labels, inst, z, valid, ir_drop):  # fmt: skip
    """Pixels ``a:b`` of the hits at ``prim`` (uint32, all ones = no hit, read as the appended
    all-zero face ``none_face``) at barycentric ``bary`` (N, 2): colour (uint8, (N, 3)) = albedo
    (texture at the interpolated uv) x interpolated vertex shading x tint, plus ``noise *
    noise_scale`` where ``noise`` has rows, rounded to 8 bits; NYU40 label, instance, z-depth
    (``t_hit``, inf = no hit), ``valid`` (a hit) and the material's IR dropout probability."""
    add_noise = noise.shape[0] > 0
    for k in range(a, b):
        p = prim[k]
        hit = p != np.uint32(0xFFFFFFFF)
        f = np.int64(p) if hit else none_face
        valid[k] = hit
        z[k] = t_hit[k] if hit else np.float32(np.inf)
        labels[k] = face_label[f]
        inst[k] = face_inst[f]
        ir_drop[k] = face_ir[f]
        w1, w2 = bary[k, 0], bary[k, 1]
        u = face_attr[f, 0] + face_attr[f, 2] * w1 + face_attr[f, 4] * w2
        v = face_attr[f, 1] + face_attr[f, 3] * w1 + face_attr[f, 5] * w2
        sh = face_attr[f, 6] + face_attr[f, 7] * w1 + face_attr[f, 8] * w2
        m = face_mat[f]
        # bilinear texture lookup (appearance.sample_texture)
        x = u * texels_per_m[m]
        y = v * texels_per_m[m]
        x0, y0 = np.float32(np.floor(x)), np.float32(np.floor(y))
        fx, fy = x - x0, y - y0
        i = tex_offset[m] + (np.int32(y0) & tex_mask) * row + (np.int32(x0) & tex_mask)
        t00, t01, t10, t11 = flat[i], flat[i + 1], flat[i + row], flat[i + row + 1]
        top = t00 + (t01 - t00) * fx
        t = top + (t10 + (t11 - t10) * fx - top) * fy
        w = half_amount[m] * (np.float32(1.0) + t)
        for c in range(3):
            val = (base[m, c] + delta[m, c] * w) * (sh * tint[c])
            if add_noise:
                val = val + noise[k, c] * noise_scale
            q = np.rint(val * np.float32(255.0))
            if q < np.float32(0.0):
                q = np.float32(0.0)
            elif q > np.float32(255.0):
                q = np.float32(255.0)
            color[k, c] = np.uint8(q)


@njit(**OPTS)
def depth_edges(z, valid, rel, jump, ring):
    """Depth discontinuities of the z-depth ``z`` (H, W) float32, read as 1e9 where not
    ``valid``: ``jump`` (uint8) marks both pixels of a neighbour pair (right or below) whose
    depths differ by more than ``rel`` x the nearer; ``ring`` (bool) the other pixels of their
    3x3 neighbourhoods. Returns the smallest valid depth (inf when none)."""
    h, w = z.shape
    far = np.float32(1e9)
    jump[:] = 0
    z_min = np.inf
    for r in range(h):
        for c in range(w):
            z0 = z[r, c] if valid[r, c] else far
            if valid[r, c] and z0 < z_min:
                z_min = z0
            if c + 1 < w:
                z1 = z[r, c + 1] if valid[r, c + 1] else far
                if abs(z1 - z0) > rel * min(z1, z0):
                    jump[r, c] = 1
                    jump[r, c + 1] = 1
            if r + 1 < h:
                z1 = z[r + 1, c] if valid[r + 1, c] else far
                if abs(z1 - z0) > rel * min(z1, z0):
                    jump[r, c] = 1
                    jump[r + 1, c] = 1
    # ring: the 3x3 dilation of jump (along rows, then along columns), less jump itself
    hz = np.empty((h, w), np.bool_)
    for r in range(h):
        for c in range(w):
            hz[r, c] = jump[r, c] != 0 or (c > 0 and jump[r, c - 1] != 0) or (c + 1 < w and jump[r, c + 1] != 0)
    for r in range(h):
        for c in range(w):
            ring[r, c] = jump[r, c] == 0 and (hz[r, c] or (r > 0 and hz[r - 1, c]) or (r + 1 < h and hz[r + 1, c]))
    return z_min


@njit(**OPTS)
def keep_mask(valid, normals, dirs, inv_norm, c0, c1, r0, r1, jump, ring, p_jump, p_ring, keep):
    """Pixels kept by the grazing-incidence test (p rising from 0 at cos = ``c0`` to 1 at
    ``c1``, in float64 as NumPy promoted it) and the edge tests (``jump`` pixels dropped with
    p = ``p_jump``, ``ring`` pixels with ``p_ring``), from uniform draws ``r0``, ``r1``."""
    span = c0 - c1
    for k in range(valid.shape[0]):
        if not valid[k]:
            keep[k] = False
            continue
        cos = abs(normals[k, 0] * dirs[k, 0] + normals[k, 1] * dirs[k, 1] + normals[k, 2] * dirs[k, 2]) * inv_norm[k]
        p = (c0 - np.float64(cos)) / span
        p = min(max(p, 0.0), 1.0)
        ok = np.float64(r0[k]) >= p
        if (jump[k] and r1[k] < p_jump) or (ring[k] and r1[k] < p_ring):
            ok = False
        keep[k] = ok


@njit(**OPTS)
def sensor_depth(z, valid, keep, blob, p_drop, r2, speckle, g, fb, q, min_q, lo, hi, out):
    """Kinect-like depth of the exact z-depth ``z`` at the ``keep`` pixels (0 elsewhere): IR
    dropout blobs (``blob < p_drop``, skipped when ``blob`` is empty), speckle (``r2 <
    speckle``), Gaussian disparity noise ``g`` with the axial std of ``SensorModel.axial_std``,
    disparity quantisation to 1 / ``q`` pixel, then the range [``lo``, ``hi``]."""
    use_blob = blob.shape[0] > 0
    for k in range(z.shape[0]):
        zz = z[k] if valid[k] else np.float32(1.0)
        ax = np.float32(0.0012) + np.float32(0.0019) * ((zz - np.float32(0.4)) * (zz - np.float32(0.4)))
        dd = fb / zz + g[k] * ax * (fb / (zz * zz))
        dq = max(np.rint(dd * q) / q, min_q)
        d = fb / dq
        ok = keep[k] and r2[k] >= speckle
        if use_blob and blob[k] < p_drop[k]:
            ok = False
        if not ok:
            d = np.float32(0.0)
        if not (np.isfinite(d) and d >= lo and d <= hi):
            d = np.float32(0.0)
        out[k] = d
