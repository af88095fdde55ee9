"""Surface appearance of the synthetic rooms: materials, a bank of tileable procedural textures,
Lambertian shading from point lights plus ambient.

Albedo at a surface point = base + (accent - base) * amount * (0.5 + 0.5 * tex(uv / scale)), with
``tex`` in [-1, 1] a tileable texture of the bank (bilinear lookup) and ``uv`` the surface's texture coordinates
in metres. Colour = albedo * (ambient + sum_k diffuse_k max(0, n.l_k) / (1 + (d_k / d0)^2)) * tint,
or albedo alone for emissive surfaces (window panes). The same function colours the ground-truth
mesh's vertices and the rendered pixels, so the two agree.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

TEX_SIZE = 256
TEXTURES = ("noise", "wood", "fabric", "tiles", "planks", "blobs", "stripes", "grain")
TEX = {name: i for i, name in enumerate(TEXTURES)}


@dataclass(frozen=True)
class Material:
    """base / accent: RGB in [0, 1]; texture: a name in ``TEXTURES``; amount: how far the texture
    pulls the albedo toward ``accent``; scale: metres per texture tile. ``ir_dropout``: probability
    that the depth sensor returns nothing on it (glass)."""

    base: tuple
    accent: tuple
    texture: str = "noise"
    amount: float = 0.2
    scale: float = 1.0
    emissive: bool = False
    two_sided: bool = False
    ir_dropout: float = 0.0


def _periodic_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Tileable value noise on a size x size grid with ``cells`` lattice cells per side."""
    lat = rng.uniform(-1, 1, (cells, cells))
    x = np.arange(size) * cells / size
    i0 = np.floor(x).astype(int)
    f = x - i0
    f = f * f * (3 - 2 * f)
    i1 = (i0 + 1) % cells
    a = lat[i0][:, i0] * (1 - f)[None] + lat[i0][:, i1] * f[None]
    b = lat[i1][:, i0] * (1 - f)[None] + lat[i1][:, i1] * f[None]
    return a * (1 - f)[:, None] + b * f[:, None]


def _fbm(rng, size, base_cells, octaves=4):
    out = sum(_periodic_noise(rng, size, base_cells * 2**k) * 0.5**k for k in range(octaves))
    return out / np.abs(out).max()


def texture_bank(seed: int = 7) -> np.ndarray:
    """(len(TEXTURES), TEX_SIZE, TEX_SIZE) float32 in [-1, 1]; fixed, part of the generator."""
    rng = np.random.default_rng(seed)
    n = TEX_SIZE
    y, x = np.mgrid[0:n, 0:n] / n
    noise = _fbm(rng, n, 4)
    wood = np.sin(2 * np.pi * (6 * x + 1.5 * _fbm(rng, n, 2, 3))) * 0.8 + 0.2 * _fbm(rng, n, 16, 2)
    fabric = 0.6 * np.sin(2 * np.pi * 32 * x) * np.sin(2 * np.pi * 32 * y) + 0.4 * _fbm(rng, n, 8, 3)
    tx, ty = (x * 2) % 1.0, (y * 2) % 1.0
    grout = (np.minimum(np.minimum(tx, 1 - tx), np.minimum(ty, 1 - ty)) < 0.02).astype(float)
    tiles = 2 * grout - 1 + 0.15 * _fbm(rng, n, 8, 2) * (1 - grout)
    row = np.floor(y * 8)
    shift = (row * 0.37) % 1.0
    joint = (np.abs((y * 8) % 1.0 - 0.5) > 0.47) | (np.abs(((x + shift) * 2) % 1.0 - 0.5) > 0.495)
    planks = np.where(joint, 1.0, 0.5 * np.sin(2 * np.pi * (24 * y + 2 * _fbm(rng, n, 4, 3))) - 0.3)
    blobs = np.tanh(3 * _fbm(rng, n, 3, 3))
    stripes = np.sign(np.sin(2 * np.pi * 8 * x)) * 0.8 + 0.2 * _fbm(rng, n, 8, 2)
    grain = np.clip(2.5 * _fbm(rng, n, 32, 2), -1, 1)
    bank = np.stack([noise, wood, fabric, tiles, planks, blobs, stripes, grain])
    return np.clip(bank, -1, 1).astype(np.float32)


_BANK = texture_bank()


def _padded(bank: np.ndarray) -> np.ndarray:
    """The bank with one wrapped row and column appended, flattened: a texel's right and lower
    neighbours are then at +1 and +(TEX_SIZE + 1) without wrapping arithmetic."""
    return np.pad(bank, ((0, 0), (0, 1), (0, 1)), mode="wrap").reshape(-1)


_FLAT = _padded(_BANK)
_ROW = TEX_SIZE + 1


def sample_texture(tex_offset: np.ndarray, uv: np.ndarray, texels_per_m: np.ndarray) -> np.ndarray:
    """Bilinear lookup, float32 (N,), of the textures starting at ``tex_offset`` (N,) in the
    padded flat bank, at uv (N, 2) metres with ``texels_per_m`` (N,). Tiles wrap."""
    x = uv[:, 0] * texels_per_m
    y = uv[:, 1] * texels_per_m
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    i = tex_offset + (y0.astype(np.int32) & (TEX_SIZE - 1)) * _ROW + (x0.astype(np.int32) & (TEX_SIZE - 1))
    t00, t01, t10, t11 = np.take(_FLAT, i), np.take(_FLAT, i + 1), np.take(_FLAT, i + _ROW), np.take(_FLAT, i + _ROW + 1)
    top = t00 + (t01 - t00) * fx
    return top + (t10 + (t11 - t10) * fx - top) * fy


@dataclass(frozen=True)
class MaterialTable:
    """Materials of a whole scene as arrays, indexed by the global material id of a triangle."""

    base: np.ndarray  # (K, 3) float32
    delta: np.ndarray  # (K, 3) accent - base
    tex_offset: np.ndarray  # (K,) int32 start of the material's texture in the padded flat bank
    half_amount: np.ndarray  # (K,) amount / 2
    texels_per_m: np.ndarray  # (K,) TEX_SIZE / scale
    emissive: np.ndarray  # (K,) bool
    two_sided: np.ndarray
    ir_dropout: np.ndarray  # (K,) float32

    @classmethod
    def of(cls, materials: list[Material]) -> "MaterialTable":
        f = np.float32
        base = np.array([m.base for m in materials], f)
        return cls(
            base, np.array([m.accent for m in materials], f) - base,
            np.array([TEX[m.texture] * _ROW * _ROW for m in materials], np.int32), np.array([0.5 * m.amount for m in materials], f),
            np.array([TEX_SIZE / m.scale for m in materials], f), np.array([m.emissive for m in materials], bool),
            np.array([m.two_sided for m in materials], bool), np.array([m.ir_dropout for m in materials], f),
        )  # fmt: skip

    def albedo(self, mat: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """(N, 3) float32 albedo of points with material ids (N,) and uv (N, 2) metres:
        base + (accent - base) * amount * (0.5 + 0.5 tex)."""
        uv = np.asarray(uv, dtype=np.float32)
        t = sample_texture(np.take(self.tex_offset, mat), uv, np.take(self.texels_per_m, mat))
        w = np.take(self.half_amount, mat) * (1.0 + t)
        return np.take(self.base, mat, axis=0) + np.take(self.delta, mat, axis=0) * w[:, None]


@dataclass(frozen=True)
class Lighting:
    """Point lights (L, 3) world positions with diffuse strengths (L,), ambient term, RGB tint."""

    positions: np.ndarray
    strengths: np.ndarray
    ambient: float
    tint: tuple
    falloff_m: float = 3.0

    def shade(self, points: np.ndarray, normals: np.ndarray, two_sided: np.ndarray) -> np.ndarray:
        """(N,) float32 irradiance factor at points with unit normals."""
        out = np.full(len(points), self.ambient, dtype=np.float64)
        for p, s in zip(self.positions, self.strengths):
            d = p - points
            dist = np.linalg.norm(d, axis=1)
            cos = (normals * d).sum(1) / np.maximum(dist, 1e-9)
            cos = np.where(two_sided, np.abs(cos), np.maximum(cos, 0.0))
            out += s * cos / (1.0 + (dist / self.falloff_m) ** 2)
        return out.astype(np.float32)


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------- palettes


def hsv(h, s, v) -> tuple:
    return tuple(float(c) for c in colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1))))


def _shift(c: tuple, dv: float, ds: float = 0.0) -> tuple:
    h, s, v = colorsys.rgb_to_hsv(*c)
    return hsv(h, s + ds, v + dv)


def material(rng: np.random.Generator, kind: str) -> Material:
    """A random material of a family: wood, paint, fabric, metal, ceramic, wall, floor, ceiling,
    glass, canvas, plastic, paper, plant, dark."""
    u = rng.uniform
    if kind == "wood":
        b = hsv(u(0.05, 0.11), u(0.35, 0.75), u(0.3, 0.85))
        return Material(b, _shift(b, -0.25, 0.1), "wood", u(0.4, 0.9), u(0.3, 0.9))
    if kind == "paint":
        b = hsv(u(0, 1), u(0.0, 0.6), u(0.35, 0.95))
        return Material(b, _shift(b, -0.15), rng.choice(["noise", "grain"]), u(0.1, 0.35), u(0.3, 1.5))
    if kind == "fabric":
        b = hsv(u(0, 1), u(0.15, 0.8), u(0.25, 0.9))
        return Material(b, _shift(b, -0.3, 0.1), rng.choice(["fabric", "noise", "stripes", "blobs"], p=[0.45, 0.3, 0.15, 0.1]), u(0.2, 0.8), u(0.15, 0.8))
    if kind == "metal":
        b = hsv(u(0, 1), u(0.0, 0.1), u(0.15, 0.85))
        return Material(b, _shift(b, 0.15), "grain", u(0.2, 0.5), u(0.2, 0.6))
    if kind == "ceramic":
        b = hsv(u(0.05, 0.6), u(0.0, 0.08), u(0.82, 0.97))
        return Material(b, _shift(b, -0.12), "noise", u(0.1, 0.3), u(0.4, 1.2))
    if kind == "wall":
        b = hsv(u(0, 1), u(0.0, 0.25), u(0.62, 0.95))
        tex = rng.choice(["noise", "stripes", "grain", "blobs"], p=[0.55, 0.15, 0.2, 0.1])
        return Material(b, _shift(b, -0.12), tex, u(0.15, 0.5), u(0.6, 2.0))
    if kind == "floor":
        r = rng.uniform()
        if r < 0.45:
            b = hsv(u(0.05, 0.1), u(0.3, 0.7), u(0.35, 0.8))
            return Material(b, _shift(b, -0.3, 0.1), "planks", u(0.6, 1.0), u(1.5, 3.0))
        if r < 0.75:
            b = hsv(u(0, 1), u(0.0, 0.2), u(0.5, 0.9))
            return Material(b, _shift(b, -0.35), "tiles", 1.0, u(0.6, 1.2))
        b = hsv(u(0, 1), u(0.1, 0.5), u(0.25, 0.7))
        return Material(b, _shift(b, -0.2), "fabric", u(0.3, 0.7), u(0.2, 0.5))
    if kind == "ceiling":
        b = hsv(u(0, 1), u(0.0, 0.06), u(0.85, 0.97))
        return Material(b, _shift(b, -0.1), "noise", u(0.1, 0.3), u(1.0, 2.0))
    if kind == "glass":
        b = hsv(u(0.5, 0.62), u(0.05, 0.35), u(0.8, 1.0))
        return Material(b, hsv(u(0.2, 0.4), u(0.2, 0.5), u(0.4, 0.7)), "blobs", u(0.3, 0.8), u(0.8, 2.0), emissive=True, ir_dropout=u(0.5, 0.95))
    if kind == "canvas":
        b = hsv(u(0, 1), u(0.2, 0.9), u(0.3, 1.0))
        return Material(b, hsv(u(0, 1), u(0.3, 1.0), u(0.1, 0.9)), rng.choice(["blobs", "stripes", "noise"], p=[0.6, 0.2, 0.2]), u(0.7, 1.0), u(0.2, 0.8))
    if kind == "plastic":
        b = hsv(u(0, 1), u(0.2, 0.9), u(0.3, 0.95))
        return Material(b, _shift(b, -0.15), "noise", u(0.05, 0.2), u(0.2, 0.5))
    if kind == "paper":
        b = hsv(u(0.05, 0.15), u(0.1, 0.5), u(0.5, 0.85))
        return Material(b, _shift(b, -0.2), rng.choice(["grain", "noise"]), u(0.2, 0.5), u(0.1, 0.4))
    if kind == "plant":
        b = hsv(u(0.22, 0.38), u(0.4, 0.8), u(0.25, 0.6))
        return Material(b, _shift(b, -0.2), "blobs", u(0.5, 1.0), u(0.05, 0.15))
    if kind == "dark":
        b = hsv(u(0, 1), u(0.0, 0.2), u(0.03, 0.15))
        return Material(b, _shift(b, 0.1), "grain", u(0.1, 0.3), u(0.2, 0.5))
    raise ValueError(f"unknown material family {kind!r}")
