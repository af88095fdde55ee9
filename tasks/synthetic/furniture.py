"""Part-based floor furniture of the synthetic rooms, one builder per kind.

A builder draws sizes and materials from ``rng`` and returns a ``Template``: parts in the object
frame (x = width, y = depth with the front at +y, z up, origin on the floor under the centre),
the NYU40 label, the surfaces clutter may rest on, and attached children (chairs of a dining set,
pillows on a bed, books on shelves, a sink on a counter) with their pose in the parent frame.
Similar classes are built alike on purpose (desk / table, cabinet / counter / dresser, sofa /
armchair), as in real rooms where geometry alone does not tell them apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tasks.segmentation.labels import NYU40_ID as L
from tasks.synthetic.appearance import Material, material
from tasks.synthetic.geometry import OBB, pose_matrix, rot_x, yaw_matrix
from tasks.synthetic.meshes import Part, box, cylinder


@dataclass
class Template:
    """An object before placement. ``tops``: (x0, y0, x1, y1, z) rectangles clutter can stand
    on; ``children``: (Template, 4x4 pose in this frame) placed with it, each kept only where it
    fits. Placed against a wall, the object's back (its smallest y) faces the wall."""

    label: int
    name: str
    parts: list[Part]
    materials: list[Material]
    tops: list = field(default_factory=list)
    children: list = field(default_factory=list)

    def obbs(self) -> list[OBB]:
        return [p.obb() for p in self.parts]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.concatenate([b.corners() for b in self.obbs()])
        return c.min(0), c.max(0)


def _legs(x0, x1, y0, y1, z1, w, mat, round_legs=False):
    parts = []
    for x in (x0 + w / 2, x1 - w / 2):
        for y in (y0 + w / 2, y1 - w / 2):
            if round_legs:
                parts.append(cylinder(x, y, 0, z1, w / 2, material=mat))
            else:
                parts.append(box(x - w / 2, y - w / 2, 0, x + w / 2, y + w / 2, z1, mat))
    return parts


def table(rng, kind: str = "dining") -> Template:
    u = rng.uniform
    W, D, H = {"dining": (u(0.8, 1.9), u(0.7, 1.05), u(0.71, 0.78)), "coffee": (u(0.7, 1.3), u(0.45, 0.75), u(0.38, 0.5)), "side": (u(0.4, 0.6), u(0.4, 0.6), u(0.45, 0.65))}[kind]  # fmt: skip
    mats = [material(rng, rng.choice(["wood", "paint", "wood"])), material(rng, rng.choice(["metal", "wood", "paint"]))]
    t = u(0.025, 0.05)
    if kind == "dining" and rng.uniform() < 0.25:  # round pedestal table
        r = min(W, D) / 2 + 0.1
        parts = [cylinder(0, 0, H - t, H, r, material=0), cylinder(0, 0, 0.03, H - t, u(0.04, 0.07), material=1), cylinder(0, 0, 0, 0.03, r * 0.55, material=1)]
        return Template(L["table"], "round table", parts, mats, tops=[(-r * 0.7, -r * 0.7, r * 0.7, r * 0.7, H)])
    parts = [box(-W / 2, -D / 2, H - t, W / 2, D / 2, H, 0)]
    inset, w = u(0.0, 0.08), u(0.035, 0.075)
    parts += _legs(-W / 2 + inset, W / 2 - inset, -D / 2 + inset, D / 2 - inset, H - t, w, 1, rng.uniform() < 0.3)
    if rng.uniform() < 0.5 and kind != "side":  # apron between the legs
        a, z0 = 0.015, H - t - u(0.06, 0.1)
        xi, yi = W / 2 - inset - w, D / 2 - inset - w
        parts += [box(-xi, yi - a, z0, xi, yi, H - t, 0), box(-xi, -yi, z0, xi, -yi + a, H - t, 0)]
    if kind == "coffee" and rng.uniform() < 0.5:  # lower shelf
        parts.append(box(-W / 2 + inset + w, -D / 2 + inset + w, 0.08, W / 2 - inset - w, D / 2 - inset - w, 0.1, 0))
    return Template(L["table"], f"{kind} table", parts, mats, tops=[(-W / 2, -D / 2, W / 2, D / 2, H)])


def desk(rng) -> Template:
    u = rng.uniform
    W, D, H, t = u(0.9, 1.8), u(0.5, 0.8), u(0.71, 0.77), u(0.02, 0.04)
    mats = [material(rng, rng.choice(["wood", "paint"])), material(rng, rng.choice(["metal", "paint", "wood"])), material(rng, "metal")]
    parts = [box(-W / 2, -D / 2, H - t, W / 2, D / 2, H, 0)]
    style = rng.choice(["legs", "panels", "pedestal"])
    if style == "legs":
        parts += _legs(-W / 2, W / 2, -D / 2, D / 2, H - t, u(0.03, 0.06), 1, rng.uniform() < 0.3)
    else:
        p = u(0.018, 0.03)
        parts += [box(-W / 2, -D / 2, 0, -W / 2 + p, D / 2, H - t, 1)]
        if style == "panels":
            parts.append(box(W / 2 - p, -D / 2, 0, W / 2, D / 2, H - t, 1))
            parts.append(box(-W / 2 + p, -D / 2 + 0.02, H - t - u(0.25, 0.45), W / 2 - p, -D / 2 + 0.02 + p, H - t, 1))
        else:  # drawer pedestal on the right
            pw, n = u(0.35, 0.45), int(rng.integers(2, 4))
            parts.append(box(W / 2 - pw, -D / 2, 0, W / 2, D / 2 - 0.02, H - t, 1))
            hd = (H - t - 0.04) / n
            for k in range(n):
                z0 = 0.04 + k * hd
                parts.append(box(W / 2 - pw + 0.01, D / 2 - 0.02, z0 + 0.003, W / 2 - 0.01, D / 2, z0 + hd - 0.003, 1))
                parts.append(box(W / 2 - pw / 2 - 0.05, D / 2, z0 + hd / 2 - 0.008, W / 2 - pw / 2 + 0.05, D / 2 + 0.02, z0 + hd / 2 + 0.008, 2))
    return Template(L["desk"], f"desk ({style})", parts, mats, tops=[(-W / 2, -D / 2, W / 2, D / 2, H)])


def chair(rng) -> Template:
    u = rng.uniform
    style = rng.choice(["wooden", "office", "armchair"], p=[0.5, 0.3, 0.2])
    if style == "armchair":
        return _upholstered(rng, L["chair"], "armchair", u(0.65, 0.9))
    W, D, hs, t = u(0.4, 0.5), u(0.4, 0.5), u(0.42, 0.48), u(0.03, 0.07)
    mats = [material(rng, rng.choice(["wood", "fabric", "plastic", "paint"])), material(rng, rng.choice(["metal", "wood", "dark"]))]
    parts = [box(-W / 2, -D / 2, hs - t, W / 2, D / 2, hs, 0)]
    if style == "office":
        col = u(0.025, 0.04)
        parts.append(cylinder(0, 0, 0.09, hs - t, col, material=1))
        arm = u(0.28, 0.34)
        for k in range(5):
            a = 2 * np.pi * k / 5 + u(0, 0.2)
            c = yaw_matrix(a) @ np.array([col + arm / 2, 0, 0.065])
            parts.append(Part("box", c, (arm, 0.04, 0.035), R=yaw_matrix(a), material=1))
    else:
        parts += _legs(-W / 2, W / 2, -D / 2, D / 2, hs - t, u(0.025, 0.045), 1, rng.uniform() < 0.3)
    hb, tb, tilt = u(0.3, 0.5), u(0.02, 0.06), np.radians(u(3, 14))
    Rb = rot_x(tilt)
    pivot = np.array([0.0, -D / 2, hs])
    parts.append(Part("box", pivot + Rb @ np.array([0, tb / 2, hb / 2]), (W * u(0.85, 1.0), tb, hb), R=Rb, material=0))
    return Template(L["chair"], f"{style} chair", parts, mats)


def _upholstered(rng, label: int, name: str, W: float) -> Template:
    """Sofa-like seat: base, seat cushions, back, arms, feet (sofas and armchairs)."""
    u = rng.uniform
    D, hb = u(0.78, 1.0), u(0.18, 0.3)
    feet, hs, ht = u(0.03, 0.12), u(0.4, 0.48), u(0.72, 0.95)
    back_t, arm_w, arm_h = u(0.15, 0.28), u(0.08, 0.25), u(0.52, 0.68)
    if rng.uniform() < 0.15:
        arm_w = 0.0
    mats = [material(rng, "fabric"), material(rng, rng.choice(["wood", "metal", "dark"]))]
    mats.append(mats[0] if rng.uniform() < 0.6 else material(rng, "fabric"))
    parts = [box(-W / 2, -D / 2, feet, W / 2, D / 2, hb, 0)]
    for x in (-W / 2 + 0.06, W / 2 - 0.06):
        for y in (-D / 2 + 0.06, D / 2 - 0.06):
            parts.append(cylinder(x, y, 0, feet, 0.025, material=1))
    parts.append(box(-W / 2 + arm_w, -D / 2, hb, W / 2 - arm_w, -D / 2 + back_t, ht, 0))
    if arm_w > 0:
        parts += [box(-W / 2, -D / 2, hb, -W / 2 + arm_w, D / 2, arm_h, 0), box(W / 2 - arm_w, -D / 2, hb, W / 2, D / 2, arm_h, 0)]
    inner = W - 2 * arm_w
    n = max(1, int(round(inner / u(0.55, 0.8))))
    cw = inner / n
    for k in range(n):
        x0 = -W / 2 + arm_w + k * cw
        parts.append(Part("ellipsoid", (x0 + cw / 2, (-D / 2 + back_t + D / 2) / 2, (hb + hs) / 2), (cw - 0.008, D - back_t - 0.005, hs - hb), material=2, roundness=0.25))
    seat = (-W / 2 + arm_w + 0.02, -D / 2 + back_t, W / 2 - arm_w - 0.02, D / 2 - 0.05, hs)
    return Template(label, name, parts, mats, tops=[seat])


def sofa(rng) -> Template:
    t = _upholstered(rng, L["sofa"], "sofa", rng.uniform(1.4, 2.5))
    x0, y0, x1, y1, z = t.tops[0]
    for k in range(int(rng.integers(0, 3))):
        p = pillow(rng)
        x = x0 + 0.3 + k * (x1 - x0 - 0.6) if k < 2 else 0.0
        t.children.append((p, pose_matrix(yaw_matrix(rng.uniform(-0.2, 0.2)), (np.clip(x, x0 + 0.25, x1 - 0.25), y0 + 0.13, z))))
    return t


def pillow(rng) -> Template:
    u = rng.uniform
    w, d, h = u(0.35, 0.6), u(0.12, 0.2), u(0.3, 0.45)
    return Template(L["pillow"], "pillow", [Part("ellipsoid", (0, 0, h / 2), (w, d, h), roundness=u(0.3, 0.5))], [material(rng, "fabric")])


def bed(rng) -> Template:
    u = rng.uniform
    W, Ln = rng.choice([u(0.9, 1.1), u(1.35, 1.85)]), u(1.95, 2.15)
    legs, fz, mh = u(0.0, 0.15), u(0.25, 0.38), u(0.15, 0.26)
    mats = [material(rng, rng.choice(["wood", "fabric", "paint"])), material(rng, "fabric"), material(rng, "fabric")]
    hbt = u(0.04, 0.1)
    y0 = -Ln / 2 + hbt
    parts = [box(-W / 2, y0, max(legs, 0.0), W / 2, Ln / 2, fz, 0), box(-W / 2 - 0.01, -Ln / 2, 0, W / 2 + 0.01, y0, u(0.75, 1.25), 0)]
    if legs > 0.02:
        parts += _legs(-W / 2, W / 2, y0, Ln / 2, legs, 0.06, 0)
    inset = u(0.0, 0.03)
    top = fz + mh
    parts.append(box(-W / 2 + inset, y0 + inset, fz, W / 2 - inset, Ln / 2 - inset, top, 1))
    if rng.uniform() < 0.75:  # duvet over the foot two thirds, draped over the sides
        yb, th = y0 + u(0.45, 0.7), 0.03
        parts.append(box(-W / 2 + inset - 0.005, yb, top, W / 2 - inset + 0.005, Ln / 2 - inset + 0.005, top + th, 2))
        drop = u(0.1, min(0.3, top - 0.06))
        for sx in (-1, 1):
            x = sx * (W / 2 - inset + 0.005)
            parts.append(box(x, yb, top - drop, x + sx * 0.02, Ln / 2 - inset + 0.005, top + th, 2))
        parts.append(box(-W / 2 + inset - 0.005, Ln / 2 - inset + 0.005, top - drop, W / 2 - inset + 0.005, Ln / 2 - inset + 0.025, top + th, 2))
    if rng.uniform() < 0.3:
        parts.append(box(-W / 2 - 0.01, Ln / 2 + 0.03, 0, W / 2 + 0.01, Ln / 2 + 0.03 + hbt, fz + u(0.1, 0.35), 0))
    t = Template(L["bed"], "bed", parts, mats)
    n = 1 if W < 1.2 else int(rng.integers(1, 3))
    for k in range(n):
        x = 0.0 if n == 1 else (k - 0.5) * W / 2
        p = pillow(rng)
        p.parts = [Part("ellipsoid", (0, 0, 0.07), (min(0.6, W / n - 0.1), 0.38, 0.14), roundness=0.35)]
        t.children.append((p, pose_matrix(np.eye(3), (x, y0 + inset + 0.22, top))))
    return t


def _drawer_front(x0, x1, y, z0, z1, mat, handle_mat, gap=0.003):
    return [box(x0 + gap, y, z0 + gap, x1 - gap, y + 0.018, z1 - gap, mat), box((x0 + x1) / 2 - 0.05, y + 0.018, (z0 + z1) / 2 - 0.008, (x0 + x1) / 2 + 0.05, y + 0.035, (z0 + z1) / 2 + 0.008, handle_mat)]


def casework(rng, label: int, name: str, W, D, H, fronts: str, mats=None) -> Template:
    """A box body on a recessed plinth with door or drawer fronts (cabinets, dressers, night
    stands, counters' bases). Fronts stick out 18 mm (+17 mm handles) at y = D/2."""
    u = rng.uniform
    mats = mats or [material(rng, rng.choice(["wood", "paint", "paint"])), material(rng, rng.choice(["metal", "dark", "wood"]))]
    mats = mats + [material(rng, "dark")] if len(mats) < 3 else mats
    pl = u(0.04, 0.1)
    fy = D / 2 - 0.035
    parts = [box(-W / 2 + 0.02, -D / 2, 0, W / 2 - 0.02, fy - 0.04, pl, 2), box(-W / 2, -D / 2, pl, W / 2, fy, H, 0)]
    if fronts == "drawers":
        n = max(1, int(round((H - pl) / u(0.18, 0.32))))
        hd = (H - pl) / n
        cols = 2 if W > 1.0 and rng.uniform() < 0.6 else 1
        for c in range(cols):
            xa, xb = -W / 2 + c * W / cols, -W / 2 + (c + 1) * W / cols
            for k in range(n):
                parts += _drawer_front(xa, xb, fy, pl + k * hd, pl + (k + 1) * hd, 0, 1)
    else:
        n = 1 if W < 0.6 else 2 if W < 1.3 else 3
        dw = W / n
        for k in range(n):
            x0 = -W / 2 + k * dw
            parts.append(box(x0 + 0.003, fy, pl + 0.003, x0 + dw - 0.003, fy + 0.018, H - 0.003, 0))
            hx = x0 + dw - 0.05 if k % 2 == 0 else x0 + 0.05
            zc = H - 0.12 if H < 1.2 else (pl + H) / 2
            parts.append(box(hx - 0.008, fy + 0.018, zc - 0.06, hx + 0.008, fy + 0.035, zc + 0.06, 1))
    return Template(label, name, parts, mats, tops=[(-W / 2, -D / 2, W / 2, fy, H)])


def cabinet(rng) -> Template:
    u = rng.uniform
    kind = rng.choice(["low", "wardrobe", "file", "tv stand"], p=[0.4, 0.25, 0.2, 0.15])
    W, D, H = {"low": (u(0.5, 1.3), u(0.35, 0.6), u(0.5, 1.1)), "wardrobe": (u(0.8, 1.6), u(0.5, 0.65), u(1.7, 2.2)), "file": (u(0.4, 0.5), u(0.5, 0.65), u(0.65, 1.35)), "tv stand": (u(1.0, 1.8), u(0.35, 0.5), u(0.4, 0.6))}[kind]  # fmt: skip
    return casework(rng, L["cabinet"], f"{kind} cabinet", W, D, H, "drawers" if kind == "file" or rng.uniform() < 0.3 else "doors")


def dresser(rng) -> Template:
    u = rng.uniform
    return casework(rng, L["dresser"], "dresser", u(0.8, 1.6), u(0.42, 0.55), u(0.75, 1.2), "drawers")


def night_stand(rng) -> Template:
    u = rng.uniform
    return casework(rng, L["night stand"], "night stand", u(0.4, 0.55), u(0.35, 0.45), u(0.45, 0.65), rng.choice(["drawers", "doors"]))


def bookshelf(rng) -> Template:
    u = rng.uniform
    W, D, H, th = u(0.6, 1.2), u(0.25, 0.4), u(0.8, 2.2), u(0.018, 0.03)
    mats = [material(rng, rng.choice(["wood", "paint"]))]
    kick = u(0.04, 0.1)
    parts = [box(-W / 2, -D / 2, 0, -W / 2 + th, D / 2, H, 0), box(W / 2 - th, -D / 2, 0, W / 2, D / 2, H, 0), box(-W / 2 + th, -D / 2, H - th, W / 2 - th, D / 2, H, 0), box(-W / 2 + th, -D / 2, 0, W / 2 - th, D / 2 - 0.02, kick, 0)]
    parts.append(box(-W / 2 + th, -D / 2, kick, W / 2 - th, -D / 2 + 0.008, H - th, 0))
    n = max(1, int(round((H - kick) / u(0.28, 0.4))))
    gap = (H - th - kick) / n
    t = Template(L["bookshelf"], "bookshelf", parts, mats, tops=[(-W / 2, -D / 2, W / 2, D / 2, H)])
    for k in range(n):
        z = kick + k * gap
        if k > 0:
            parts.append(box(-W / 2 + th, -D / 2 + 0.008, z - th, W / 2 - th, D / 2, z, 0))
        if rng.uniform() < 0.75 and gap > 0.17:
            row = books_row(rng, W - 2 * th - 0.01, D - 0.03, gap - th - 0.02)
            t.children.append((row, pose_matrix(np.eye(3), (0, -D / 2 + 0.008 + 0.005 + (D - 0.03) / 2, z))))
    return t


def books_row(rng, width: float, depth: float, height: float) -> Template:
    """Upright books along x, centred on the origin, filling a random stretch of ``width``."""
    u = rng.uniform
    mats = [material(rng, rng.choice(["paper", "plastic", "canvas", "fabric"])) for _ in range(4)]
    fill = u(0.3, 0.95) * width
    x = -width / 2 + u(0, width - fill)
    parts = []
    while x < -width / 2 + fill - 0.02:
        w = u(0.015, 0.055)
        h, d = u(0.6, 1.0) * height, u(0.7, 1.0) * depth
        parts.append(box(x, -depth / 2, 0, x + w, -depth / 2 + d, h, int(rng.integers(0, 4))))
        x += w + u(0.0, 0.003)
    if not parts:
        parts.append(box(-0.02, -depth / 2, 0, 0.02, depth / 2, 0.8 * height, 0))
    return Template(L["books"], "books", parts, mats)


def other_furniture(rng) -> Template:
    u = rng.uniform
    kind = rng.choice(["ottoman", "bench", "stool", "radiator"])
    mats = [material(rng, rng.choice(["fabric", "wood", "paint"])), material(rng, rng.choice(["metal", "wood"]))]
    if kind == "ottoman":
        W, D, H = u(0.4, 0.9), u(0.4, 0.6), u(0.35, 0.45)
        parts = [box(-W / 2, -D / 2, 0.03, W / 2, D / 2, H, 0)] + _legs(-W / 2, W / 2, -D / 2, D / 2, 0.03, 0.04, 1)
    elif kind == "bench":
        W, D, H = u(0.9, 1.6), u(0.3, 0.45), u(0.4, 0.48)
        parts = [box(-W / 2, -D / 2, H - 0.04, W / 2, D / 2, H, 0), box(-W / 2 + 0.05, -D / 2, 0, -W / 2 + 0.08, D / 2, H - 0.04, 1), box(W / 2 - 0.08, -D / 2, 0, W / 2 - 0.05, D / 2, H - 0.04, 1)]
    elif kind == "stool":
        r, H = u(0.15, 0.2), u(0.45, 0.75)
        parts = [cylinder(0, 0, H - 0.04, H, r, material=0)] + _legs(-r * 0.7, r * 0.7, -r * 0.7, r * 0.7, H - 0.04, 0.03, 1, True)
    else:
        W, H, d = u(0.5, 1.2), u(0.45, 0.7), u(0.06, 0.1)
        mats = [material(rng, rng.choice(["ceramic", "paint", "metal"]))]
        n = int(W / 0.05)
        parts = [box(-W / 2 + k * W / n + 0.004, -d / 2, 0.12, -W / 2 + (k + 1) * W / n - 0.004, d / 2, 0.12 + H, 0) for k in range(n)]
        parts += [box(-W / 2 + 0.05, -0.02, 0, -W / 2 + 0.09, 0.02, 0.12, 0), box(W / 2 - 0.09, -0.02, 0, W / 2 - 0.05, 0.02, 0.12, 0)]
    tops = [(-W / 2, -D / 2, W / 2, D / 2, H)] if kind in ("ottoman", "bench") else []
    return Template(L["otherfurniture"], kind, parts, mats, tops=tops)


def _seat_pose(spot, yaw0: float, gap: float, chair_front: float, jitter: float) -> np.ndarray:
    """Pose of a chair facing a table edge point ``spot`` (the chair's +y points along yaw0 + 90
    deg rotated frame), its front edge ``gap`` from the edge (negative: pushed under)."""
    R0 = yaw_matrix(yaw0)
    pos = np.array([spot[0], spot[1], 0.0]) + R0 @ np.array([0.0, -(gap + chair_front), 0.0])
    return pose_matrix(yaw_matrix(yaw0 + jitter), pos)


def dining_set(rng) -> Template:
    """A table with chairs around it (pulled out, some pushed half under). Children that would
    collide with the table or each other are dropped at placement."""
    t = table(rng, "dining")
    lo, hi = t.bounds()
    ch = chair(rng)
    same = rng.uniform() < 0.8
    spots = [((0, lo[1]), 0.0), ((0, hi[1]), np.pi), ((lo[0], 0), -np.pi / 2), ((hi[0], 0), np.pi / 2)]
    if hi[0] - lo[0] > 1.3:
        q = (hi[0] - lo[0]) / 4
        spots = [((-q, lo[1]), 0.0), ((q, lo[1]), 0.0), ((-q, hi[1]), np.pi), ((q, hi[1]), np.pi)] + spots[2:]
    for spot, yaw in spots:
        if rng.uniform() < 0.25:
            continue
        c = ch if same else chair(rng)
        t.children.append((c, _seat_pose(spot, yaw, rng.uniform(-0.12, 0.3), c.bounds()[1][1], rng.uniform(-0.25, 0.25))))
    return t


def desk_set(rng) -> Template:
    t = desk(rng)
    if rng.uniform() < 0.85:
        c = chair(rng)
        hi = t.bounds()[1]
        t.children.append((c, _seat_pose((rng.uniform(-0.2, 0.2), hi[1]), np.pi, rng.uniform(-0.2, 0.35), c.bounds()[1][1], rng.uniform(-0.5, 0.5))))
    return t
