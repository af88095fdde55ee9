"""Wall-mounted items and small clutter of the synthetic rooms.

Wall items (doors, windows, pictures, curtains, whiteboards, mirrors, TVs, shelves, towels, upper
cabinets) are built in the wall's frame: origin on the wall plane at floor level, x along the
wall, y into the room, z up; nothing is at y < 2 mm, so they stand slightly proud of the wall and
their geometry is there but weak (a door protrudes 1-2.5 cm). Clutter stands on its origin (the
bottom centre) on a floor or a support surface.
"""

from __future__ import annotations

import numpy as np

from tasks.segmentation.labels import NYU40_ID as L
from tasks.synthetic.appearance import Material, material
from tasks.synthetic.furniture import Template, casework
from tasks.synthetic.geometry import rot_x
from tasks.synthetic.meshes import Part, box, cylinder

Y0 = 0.002  # back of every wall item, off the wall plane
ALONG_Y = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=np.float64)  # part z -> y
ALONG_X = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=np.float64)  # part z -> x


def _frame(x0, x1, z0, z1, w, depth, mat, y0=Y0):
    return [box(x0, y0, z0, x0 + w, depth, z1, mat), box(x1 - w, y0, z0, x1, depth, z1, mat), box(x0 + w, y0, z1 - w, x1 - w, depth, z1, mat), box(x0 + w, y0, z0, x1 - w, depth, z0 + w, mat)]


def door(rng, room_h: float) -> Template:
    u = rng.uniform
    W, H = u(0.75, 0.95), min(u(1.98, 2.12), room_h - 0.15)
    cw, cp = u(0.05, 0.09), u(0.014, 0.026)
    mats = [material(rng, rng.choice(["wood", "paint"])), material(rng, "paint"), material(rng, "metal")]
    parts = [box(-W / 2 - cw, Y0, 0, -W / 2, cp, H + cw, 1), box(W / 2, Y0, 0, W / 2 + cw, cp, H + cw, 1), box(-W / 2, Y0, H, W / 2, cp, H + cw, 1)]
    pp = u(0.006, cp - 0.004)
    parts.append(box(-W / 2 + 0.003, Y0, 0.01, W / 2 - 0.003, pp, H - 0.003, 0))
    if rng.uniform() < 0.6:  # raised panels
        rows = int(rng.integers(2, 4))
        m = u(0.08, 0.14)
        hz = (H - 0.01 - m * (rows + 1)) / rows
        for k in range(rows):
            z0 = 0.01 + m + k * (hz + m)
            parts.append(box(-W / 2 + m, pp, z0, W / 2 - m, pp + 0.006, z0 + hz, 0))
    side = rng.choice([-1.0, 1.0])
    hx = side * (W / 2 - u(0.06, 0.09))
    parts.append(Part("cylinder", (hx, pp + 0.003, 1.0), (0.06, 0.06, 0.006), R=ALONG_Y, material=2))
    if rng.uniform() < 0.5:
        parts.append(Part("cylinder", (hx, pp + 0.006 + 0.03, 1.0), (0.05, 0.05, 0.06), R=ALONG_Y, material=2))
    else:
        parts.append(box(hx, pp + 0.006, 0.99, hx - side * 0.12, pp + 0.06, 1.01, 2))
    return Template(L["door"], "door", parts, mats)


def window(rng, room_h: float, covering: str) -> Template:
    """A framed window with a glass pane (depth sensors see little there), maybe a sill, and a
    ``covering``: "curtain", "blinds" or "none" (children)."""
    u = rng.uniform
    W, H = u(0.6, 2.0), u(0.7, 1.5)
    z0 = u(0.6, 1.1)
    H = min(H, room_h - 0.3 - z0)
    fw, fp = u(0.04, 0.08), u(0.03, 0.06)
    mats = [material(rng, rng.choice(["paint", "wood", "metal"])), material(rng, "glass")]
    parts = _frame(-W / 2, W / 2, z0, z0 + H, fw, fp, 0)
    parts.append(box(-W / 2 + fw, Y0, z0 + fw, W / 2 - fw, 0.008, z0 + H - fw, 1))
    for k in range(int(rng.integers(0, 3))):
        x = -W / 2 + (k + 1) * W / (k + 2) if k else 0.0
        parts.append(box(x - 0.02, 0.008, z0 + fw, x + 0.02, 0.6 * fp, z0 + H - fw, 0))
    sill = 0.0
    if rng.uniform() < 0.6:
        sill = u(0.08, 0.2)
        parts.append(box(-W / 2 - 0.05, Y0, z0 - 0.04, W / 2 + 0.05, sill, z0, 0))
    t = Template(L["window"], "window", parts, mats)
    top = z0 + H
    if covering == "curtain":
        t.children.append((curtain(rng, W, top, z0, max(fp, sill), room_h), np.eye(4)))
    elif covering == "blinds":
        t.children.append((blinds(rng, W, top, z0, fp, sill), np.eye(4)))
    return t


def curtain(rng, W, top, bottom, proud, room_h) -> Template:
    u = rng.uniform
    d = u(0.04, 0.08)
    yc = max(u(0.08, 0.15), proud + d / 2 + 0.02)
    zr = min(top + u(0.08, 0.25), room_h - 0.04)
    ext = u(0.15, 0.45)
    long_ = rng.uniform() < 0.6
    zb = 0.02 if long_ else max(0.05, bottom - u(0.05, 0.15))
    fab = material(rng, "fabric")
    mats = [Material(fab.base, fab.accent, fab.texture, fab.amount, fab.scale, two_sided=True), material(rng, "metal")]
    x0, x1 = -W / 2 - ext, W / 2 + ext
    parts = [Part("cylinder", (0, yc, zr), (0.024, 0.024, x1 - x0), R=ALONG_X, material=1)]
    for x in (x0 + 0.03, x1 - 0.03):
        parts.append(box(x - 0.01, Y0, zr - 0.01, x + 0.01, yc - 0.013, zr + 0.01, 1))
    for sx in (-1, 1):
        pw = u(0.3, 0.7) if rng.uniform() < 0.85 else W / 2 + ext - 0.02
        xa = x0 + 0.01 if sx < 0 else x1 - 0.01 - pw
        parts.append(Part("sheet", (xa + pw / 2, yc, (zb + zr - 0.025) / 2), (pw, d, zr - 0.025 - zb), material=0, waves=max(2.0, round(pw / u(0.08, 0.15)))))
    return Template(L["curtain"], "curtain", parts, mats)


def blinds(rng, W, top, bottom, fp, sill) -> Template:
    u = rng.uniform
    mats = [material(rng, rng.choice(["paint", "wood", "metal"]))]
    y = fp + 0.02
    z_low = top - u(0.3, 1.0) * (top - bottom)
    parts = [box(-W / 2 - 0.02, Y0, top, W / 2 + 0.02, y + 0.04, top + 0.05, 0)]
    tilt = np.radians(u(10, 60))
    z = top - 0.02
    while z > max(z_low, bottom + 0.03):
        parts.append(Part("box", (0, y + 0.02, z), (W + 0.02, 0.025, 0.0025), R=rot_x(tilt), material=0))
        z -= 0.025
    return Template(L["blinds"], "blinds", parts, mats)


def picture(rng, kind: str = "picture") -> Template:
    """Pictures, mirrors and whiteboards: a frame around a flat panel."""
    u = rng.uniform
    if kind == "whiteboard":
        W, H, zc = u(0.9, 2.0), u(0.6, 1.2), u(1.35, 1.6)
        panel = Material(tuple(np.full(3, u(0.85, 0.97))), tuple(np.full(3, u(0.6, 0.8))), "noise", u(0.05, 0.2), 1.0)
        fw, ft, frame_mat = 0.015, 0.02, material(rng, "metal")
    else:
        W, H, zc = u(0.25, 1.2), u(0.2, 0.9), u(1.2, 1.75)
        panel = material(rng, "canvas") if kind == "picture" else Material((0.55, 0.6, 0.65), (0.3, 0.35, 0.4), "blobs", 0.6, 1.5)
        fw, ft, frame_mat = (u(0.01, 0.06), u(0.015, 0.04), material(rng, rng.choice(["wood", "paint", "metal"]))) if rng.uniform() < 0.75 else (0.0, u(0.01, 0.04), None)
    z0, z1 = zc - H / 2, zc + H / 2
    parts = [box(-W / 2 + fw, Y0, z0 + fw, W / 2 - fw, ft - (0.005 if fw else 0.0), z1 - fw, 0)]
    mats = [panel]
    if fw:
        parts += _frame(-W / 2, W / 2, z0, z1, fw, ft, 1)
        mats.append(frame_mat)
    if kind == "whiteboard":
        parts.append(box(-W / 2 + 0.1, Y0, z0 - 0.03, W / 2 - 0.1, 0.07, z0, 1))
    return Template(L[kind], kind, parts, mats)


def wall_tv(rng) -> Template:
    u = rng.uniform
    W = u(0.7, 1.4)
    zc, t = u(1.0, 1.5), u(0.03, 0.06)
    return Template(L["television"], "television", [box(-W / 2, Y0 + 0.02, zc - W * 0.28, W / 2, Y0 + 0.02 + t, zc + W * 0.28, 0), box(-0.1, Y0, zc - 0.1, 0.1, Y0 + 0.02, zc + 0.1, 0)], [material(rng, "dark")])


def wall_shelf(rng) -> Template:
    u = rng.uniform
    W, D, z = u(0.6, 1.2), u(0.18, 0.3), u(1.1, 1.8)
    mats = [material(rng, rng.choice(["wood", "paint"])), material(rng, "metal")]
    parts = [box(-W / 2, Y0, z - 0.025, W / 2, D, z, 0)]
    for x in (-W / 2 + 0.1, W / 2 - 0.1):
        parts.append(box(x - 0.01, Y0, z - 0.2, x + 0.01, D * 0.8, z - 0.025, 1))
    return Template(L["shelves"], "shelves", parts, mats, tops=[(-W / 2, Y0, W / 2, D, z)])


def towel(rng) -> Template:
    u = rng.uniform
    w, zr, h = u(0.3, 0.7), u(0.9, 1.4), u(0.25, 0.5)
    mats = [material(rng, "fabric"), material(rng, "metal")]
    parts = [Part("cylinder", (0, 0.06, zr), (0.02, 0.02, w + 0.1), R=ALONG_X, material=1), box(-w / 2 - 0.06, Y0, zr - 0.01, -w / 2 - 0.04, 0.05, zr + 0.01, 1)]
    parts.append(box(-w / 2, 0.045, zr - h, w / 2, 0.075, zr - 0.011, 0))
    return Template(L["towel"], "towel", parts, mats)


def upper_cabinet(rng, room_h: float) -> Template:
    u = rng.uniform
    z0 = u(1.4, 1.6)
    H = min(u(0.55, 0.85), room_h - 0.05 - z0)
    D = u(0.3, 0.36)
    c = casework(rng, L["cabinet"], "wall cabinet", u(0.5, 1.2), D, H + 0.05, "doors")
    parts = [Part(p.kind, p.center + np.array([0, D / 2 + Y0, z0 - 0.05]), p.size, p.R, p.material) for p in c.parts[1:]]
    return Template(L["cabinet"], "wall cabinet", parts, c.materials)


# ---------------------------------------------------------------- clutter


def clutter(rng, kind: str) -> Template:
    """A small object standing on its origin: box, lamp, floor lamp, monitor, bin, plant, bag,
    clothes, laptop, bottle, book stack, tv (on a stand)."""
    u = rng.uniform
    if kind in ("box", "small box"):
        w, d, h = (u(0.15, 0.6), u(0.15, 0.5), u(0.1, 0.45)) if kind == "box" else (u(0.08, 0.35), u(0.08, 0.3), u(0.05, 0.3))
        return Template(L["box"], "box", [box(-w / 2, -d / 2, 0, w / 2, d / 2, h)], [material(rng, rng.choice(["paper", "plastic"]))])
    if kind in ("lamp", "floor lamp"):
        big = kind == "floor lamp"
        rb, hp = (u(0.12, 0.2), u(1.2, 1.6)) if big else (u(0.05, 0.09), u(0.2, 0.4))
        rs, hs = (u(0.15, 0.25), u(0.2, 0.35)) if big else (u(0.08, 0.15), u(0.12, 0.22))
        mats = [material(rng, rng.choice(["metal", "dark", "ceramic"])), material(rng, rng.choice(["fabric", "paper"]))]
        parts = [cylinder(0, 0, 0, 0.025, rb, material=0), cylinder(0, 0, 0.025, 0.025 + hp, 0.012, material=0)]
        parts.append(cylinder(0, 0, 0.025 + hp, 0.025 + hp + hs, rs, material=1, taper=u(0.5, 0.85), caps=False))
        return Template(L["lamp"], kind, parts, mats)
    if kind == "monitor":
        W = u(0.45, 0.7)
        H, mats = W * 0.6, [material(rng, "dark")]
        parts = [box(-0.1, -0.08, 0, 0.1, 0.08, 0.015), box(-0.025, -0.06, 0.015, 0.025, -0.03, 0.12), box(-W / 2, -0.03, 0.12, W / 2, 0.0, 0.12 + H)]
        return Template(L["otherprop"], "monitor", parts, mats)
    if kind == "tv":
        W = u(0.7, 1.3)
        parts = [box(-0.2, -0.1, 0, 0.2, 0.1, 0.02), box(-0.04, -0.03, 0.02, 0.04, 0.0, 0.1), box(-W / 2, -0.03, 0.1, W / 2, 0.02, 0.1 + W * 0.56)]
        return Template(L["television"], "television", parts, [material(rng, "dark")])
    if kind == "bin":
        r, h = u(0.1, 0.2), u(0.25, 0.5)
        return Template(L["otherprop"], "trash can", [cylinder(0, 0, 0, h, r, caps=False, taper=u(1.0, 1.2))], [material(rng, rng.choice(["plastic", "metal"]))])
    if kind in ("plant", "small plant"):
        r, h = (u(0.1, 0.18), u(0.2, 0.4)) if kind == "plant" else (u(0.05, 0.1), u(0.08, 0.15))
        parts = [cylinder(0, 0, 0, h, r, material=0, taper=1.2)]
        f, hf = (u(0.15, 0.32), u(1.0, 2.2)) if kind == "plant" else (u(1.2, 2.0) * r, u(0.8, 1.5))
        parts.append(Part("ellipsoid", (0, 0, h + f * hf), (2 * f, 2 * f, 2 * f * hf), material=1))
        return Template(L["otherprop"], "plant", parts, [material(rng, rng.choice(["ceramic", "plastic"])), material(rng, "plant")])
    if kind in ("bag", "clothes"):
        w, d, h = (u(0.25, 0.45), u(0.15, 0.25), u(0.25, 0.45)) if kind == "bag" else (u(0.3, 0.55), u(0.3, 0.5), u(0.05, 0.12))
        return Template(L[kind], kind, [Part("ellipsoid", (0, 0, h / 2), (w, d, h), roundness=u(0.3, 0.7))], [material(rng, "fabric")])
    if kind == "laptop":
        w, d = u(0.3, 0.38), u(0.22, 0.26)
        R = rot_x(np.radians(u(5, 25)))  # lid leaning back about the hinge at the base's back edge
        parts = [box(-w / 2, -d / 2, 0, w / 2, d / 2, 0.02), Part("box", np.array([0, -d / 2, 0.02]) + R @ np.array([0, 0.004, d / 2]), (w, 0.008, d), R=R)]
        return Template(L["otherprop"], "laptop", parts, [material(rng, rng.choice(["metal", "dark"]))])
    if kind == "bottle":
        r, h = u(0.03, 0.05), u(0.12, 0.3)
        return Template(L["otherprop"], "bottle", [cylinder(0, 0, 0, h, r, taper=u(0.4, 1.0))], [material(rng, rng.choice(["plastic", "ceramic", "glass"]))])
    if kind == "book stack":
        parts, z = [], 0.0
        for k in range(int(rng.integers(2, 6))):
            w, d, h = u(0.13, 0.25), u(0.17, 0.3), u(0.015, 0.05)
            parts.append(box(-w / 2, -d / 2, z, w / 2, d / 2, z + h, k % 3))
            z += h
        return Template(L["books"], "books", parts, [material(rng, rng.choice(["paper", "canvas", "plastic"])) for _ in range(3)])
    raise ValueError(f"unknown clutter kind {kind!r}")



