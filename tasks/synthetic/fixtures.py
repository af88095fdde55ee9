"""Kitchen and bathroom fixtures of the synthetic rooms (counters, sinks, refrigerators, toilets,
bathtubs with shower curtains); conventions as in ``tasks.synthetic.furniture``."""

from __future__ import annotations

import numpy as np

from tasks.segmentation.labels import NYU40_ID as L
from tasks.synthetic.appearance import Material, material
from tasks.synthetic.furniture import Template, casework
from tasks.synthetic.geometry import pose_matrix
from tasks.synthetic.meshes import Part, box, cylinder


def counter(rng) -> Template:
    """A counter top on a base; the base is its own ``cabinet`` object half of the time (as
    ScanNet annotates kitchens), and a sink may stand on it."""
    u = rng.uniform
    W, D, H, t = u(0.8, 2.6), u(0.55, 0.65), u(0.86, 0.94), u(0.03, 0.045)
    top_mat = material(rng, rng.choice(["ceramic", "wood", "paint", "dark"]))
    base = casework(rng, L["cabinet"], "base cabinet", W, D - 0.03, H - t, "drawers" if rng.uniform() < 0.3 else "doors")
    base.parts = [Part(p.kind, p.center - np.array([0, 0.015, 0]), p.size, p.R, p.material, p.omit) for p in base.parts]
    slab = box(-W / 2, -D / 2, H - t, W / 2, D / 2, H, 0)
    if rng.uniform() < 0.5:
        tpl = Template(L["counter"], "counter", [slab], [top_mat], tops=[(-W / 2, -D / 2, W / 2, D / 2, H)])
        tpl.children.append((base, np.eye(4)))
    else:
        k = len(base.materials)
        parts = [Part(p.kind, p.center, p.size, p.R, p.material, p.omit) for p in base.parts] + [Part("box", slab.center, slab.size, material=k)]
        tpl = Template(L["counter"], "counter", parts, base.materials + [top_mat], tops=[(-W / 2, -D / 2, W / 2, D / 2, H)])
    if rng.uniform() < 0.6:
        s = basin(rng, W, D, kitchen=rng.uniform() < 0.6)
        tpl.children.append((s, pose_matrix(np.eye(3), (u(-0.3, 0.3) * max(W - 0.7, 0.0), 0.0, H))))
    return tpl


def basin(rng, W: float, D: float, kitchen: bool) -> Template:
    """A sink standing on a surface: a basin of five boards and a faucet, origin at its bottom."""
    u = rng.uniform
    bw, bd, bh, th = min(W - 0.1, u(0.4, 0.75)), min(D - 0.08, u(0.35, 0.48)), u(0.1, 0.2), u(0.015, 0.03)
    mats = [material(rng, "metal" if kitchen else "ceramic"), material(rng, "metal")]
    parts = [box(-bw / 2, -bd / 2, 0, bw / 2, bd / 2, th, 0), box(-bw / 2, -bd / 2, th, -bw / 2 + th, bd / 2, bh, 0), box(bw / 2 - th, -bd / 2, th, bw / 2, bd / 2, bh, 0)]
    parts += [box(-bw / 2 + th, -bd / 2, th, bw / 2 - th, -bd / 2 + th, bh, 0), box(-bw / 2 + th, bd / 2 - th, th, bw / 2 - th, bd / 2, bh, 0)]
    fy = -bd / 2 - 0.03
    if fy - 0.025 > -D / 2:
        parts += [cylinder(0, fy, 0, u(0.18, 0.3), 0.015, material=1)]
        zt = parts[-1].center[2] + parts[-1].size[2] / 2
        parts.append(box(-0.012, fy + 0.015, zt - 0.025, 0.012, fy + 0.015 + u(0.1, 0.18), zt, 1))
    return Template(L["sink"], "sink", parts, mats)


def pedestal_sink(rng) -> Template:
    u = rng.uniform
    s = basin(rng, u(0.5, 0.65), u(0.45, 0.55), kitchen=False)
    z = u(0.66, 0.74)
    parts = [Part(p.kind, p.center + np.array([0, 0, z]), p.size, p.R, p.material) for p in s.parts]
    parts.append(cylinder(0, 0, 0, z, u(0.08, 0.13), material=0, taper=u(1.0, 1.6)))
    return Template(L["sink"], "pedestal sink", parts, s.materials)


def refrigerator(rng) -> Template:
    u = rng.uniform
    W, D, H = u(0.58, 0.9), u(0.6, 0.75), u(1.45, 1.95)
    mats = [material(rng, rng.choice(["metal", "ceramic", "paint"])), material(rng, rng.choice(["metal", "dark"])), material(rng, "dark")]
    fy = D / 2 - 0.04
    parts = [box(-W / 2, -D / 2, 0.0, W / 2, fy, H, 0)]
    split = H * u(0.3, 0.4) if rng.uniform() < 0.7 else 0.0
    zs = [0.1, split, H] if split else [0.1, H]
    for k in range(len(zs) - 1):
        parts.append(box(-W / 2 + 0.003, fy, zs[k] + 0.003, W / 2 - 0.003, fy + 0.035, zs[k + 1] - 0.003, 0))
        zc, hz = (zs[k] + zs[k + 1]) / 2, min(0.25, (zs[k + 1] - zs[k]) / 2 - 0.05)
        parts.append(box(W / 2 - 0.06, fy + 0.035, zc - hz, W / 2 - 0.04, fy + 0.06, zc + hz, 1))
    parts.append(box(-W / 2 + 0.02, fy, 0.0, W / 2 - 0.02, fy + 0.02, 0.097, 2))
    return Template(L["refridgerator"], "refrigerator", parts, mats, tops=[(-W / 2, -D / 2, W / 2, fy, H)])


def toilet(rng) -> Template:
    u = rng.uniform
    tw, td, tz0, tz1 = u(0.36, 0.46), u(0.15, 0.22), u(0.36, 0.42), u(0.72, 0.82)
    mats = [material(rng, "ceramic")]
    y0 = -0.35
    parts = [box(-tw / 2, y0, tz0, tw / 2, y0 + td, tz1, 0), box(-tw / 2 - 0.01, y0, tz1, tw / 2 + 0.01, y0 + td + 0.01, tz1 + 0.025, 0)]
    ry, rx = u(0.22, 0.27), u(0.17, 0.2)
    cy = y0 + td + 0.012 + ry
    parts.append(cylinder(0, cy - 0.04, 0, 0.22, rx * 0.6, ry * 0.6, material=0, taper=1.25))
    parts.append(cylinder(0, cy, 0.22, 0.38, rx, ry, material=0))
    parts.append(cylinder(0, cy + 0.005, 0.38, 0.4, rx, ry, material=0))
    return Template(L["toilet"], "toilet", parts, mats)


def bathtub(rng) -> Template:
    u = rng.uniform
    Ln, W, H, th = u(1.45, 1.8), u(0.68, 0.85), u(0.5, 0.6), u(0.06, 0.12)
    mats = [material(rng, "ceramic"), material(rng, "metal")]
    parts = [box(-Ln / 2, -W / 2, 0, Ln / 2, W / 2, 0.1, 0), box(-Ln / 2, -W / 2, 0.1, Ln / 2, -W / 2 + th, H, 0), box(-Ln / 2, W / 2 - th, 0.1, Ln / 2, W / 2, H, 0)]
    parts += [box(-Ln / 2, -W / 2 + th, 0.1, -Ln / 2 + th, W / 2 - th, H, 0), box(Ln / 2 - th, -W / 2 + th, 0.1, Ln / 2, W / 2 - th, H, 0)]
    parts.append(cylinder(-Ln / 2 + th / 2, 0, H, H + u(0.08, 0.15), 0.015, material=1))
    t = Template(L["bathtub"], "bathtub", parts, mats)
    if rng.uniform() < 0.65:
        top = u(1.9, 2.05)
        cm = material(rng, "fabric")
        sheet = Part("sheet", (0, 0.0, (H + 0.06 + top - 0.03) / 2), (Ln - 0.02, u(0.03, 0.06), top - 0.03 - H - 0.06), material=0, waves=float(rng.integers(6, 14)))
        rod = Part("cylinder", (0, 0, top), (0.025, 0.025, Ln), R=np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float), material=1)
        sc = Template(L["shower curtain"], "shower curtain", [sheet, rod], [Material(cm.base, cm.accent, cm.texture, cm.amount, cm.scale, two_sided=True), material(rng, "metal")])
        t.children.append((sc, pose_matrix(np.eye(3), (0, W / 2 + 0.05, 0))))
    return t
