"""Per-scene material textures: palettes and procedural patterns with real high-frequency detail.

Convention:
    Every texture is a periodic tile of linear albedo in surface coordinates (u, v) in metres
    (``textures.MipTexture``). On walls u runs along the wall and v up; on roofs u runs along
    the eave and v across it (roof-tile courses are rows of constant v); on the ground u, v are
    world x, y. Pattern sizes (tiles, windows, crop rows) are physical, scaled by the scene's
    ``texture_scale`` and snapped so that a whole number fits in the tile's period.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.synth.textures import MipTexture, fractal_noise

# Semantic label of every rendered pixel (``RenderedView.labels``).
LABELS = ("none", "ground", "road", "wall", "flat_roof", "pitched_roof", "tree")
LABEL = {name: i for i, name in enumerate(LABELS)}

# Texture ids: index into ``MaterialLibrary.textures``.
GRASS, SOIL, CROP, ASPHALT = 0, 1, 2, 3
FACADES = (4, 5, 6)
PITCHED_ROOFS = (7, 8, 9)
FLAT_ROOFS = (10, 11)
CROWN_BROADLEAF, CROWN_CONIFER, TRUNK = 12, 13, 14
NUM_TEXTURES = 15

# Standard deviation of the pixel-scale multiplicative detail added to every texture.
DETAIL, SOIL_DETAIL = 0.12, 0.2

# Base colours (sRGB, 0-255) each scene jitters.
_FACADE_COLORS = ((236, 228, 212), (214, 196, 168), (190, 190, 186), (176, 92, 70),
                  (226, 210, 160), (160, 170, 180), (245, 245, 240))
_TILE_COLORS = ((170, 78, 52), (120, 60, 45), (70, 70, 76), (140, 100, 70), (95, 100, 110))
_METAL_COLORS = ((150, 155, 160), (90, 110, 95), (140, 60, 50), (60, 65, 75))
_FLAT_COLORS = ((150, 150, 146), (95, 95, 98), (170, 165, 150), (120, 118, 110))


def srgb_to_linear(rgb255) -> np.ndarray:
    """sRGB 0-255 colour(s) to linear albedo in [0, 1] (gamma 2.2)."""
    return (np.asarray(rgb255, np.float32) / 255.0) ** 2.2


@dataclass(frozen=True, eq=False)
class MaterialLibrary:
    """The textures of one scene, indexed by the texture ids above."""

    textures: tuple[MipTexture, ...]


class _TileMaker:
    """Shared state of one scene's tile builders: rng, tile size, texel, pattern scale."""

    def __init__(self, rng: np.random.Generator, tile_px: int, texel_m: float, scale: float,
                 jitter: float):
        self.rng, self.n, self.texel, self.scale, self.jitter = rng, tile_px, texel_m, scale, jitter
        coords = (np.arange(tile_px) + 0.5) * texel_m
        self.u, self.v = coords[None, :], coords[:, None]
        self.period = tile_px * texel_m

    def color(self, palette) -> np.ndarray:
        """A jittered linear colour from one of ``palette``'s sRGB entries, (3,)."""
        base = np.asarray(palette[self.rng.integers(len(palette))], np.float32)
        tint = np.exp(self.rng.normal(0.0, self.jitter / 3, 3) + self.rng.normal(0.0, self.jitter))
        return srgb_to_linear(np.clip(base * tint, 0, 255))

    def noise(self, wl_min_m: float, wl_max_m: float, slope: float = 1.0,
              anisotropy: float = 1.0) -> np.ndarray:
        lo = max(wl_min_m, 2.0 * self.texel)
        hi = max(min(wl_max_m, self.period), 2.0 * lo)
        return fractal_noise(self.rng, self.n, self.texel, lo, hi, slope, anisotropy)

    def snapped(self, spacing_m: float) -> float:
        """``spacing_m`` adjusted so that a whole number of it fits the tile's period."""
        return self.period / max(1, round(self.period / spacing_m))

    def detail(self, amount: float) -> np.ndarray:
        """(n, n, 1) multiplicative noise around 1 at 4-32 texels: pixel-scale detail for
        the scene's cameras whatever their ground sample distance (texel ~ footprint / 2)."""
        band = fractal_noise(self.rng, self.n, self.texel, 4 * self.texel, 32 * self.texel, 0.5)
        return (1.0 + amount * band)[..., None]

    def grain(self, amount: float) -> np.ndarray:
        """(n, n, 1) multiplicative texel-scale grain around 1."""
        return (1.0 + amount * self.noise(0.0, 0.3 * self.scale, slope=0.3))[..., None]

    @staticmethod
    def mix(a, b, t) -> np.ndarray:
        t = np.clip(t, 0.0, 1.0)[..., None]
        return np.asarray(a) * (1 - t) + np.asarray(b) * t


def _vegetation(m: _TileMaker, dark, light, patch_m: float, contrast: float,
                fine_amount: float = 0.12, grain: float = 0.2) -> np.ndarray:
    patches = m.noise(0.1 * patch_m, patch_m * 8, slope=1.0)
    fine = m.noise(0.0, 0.25 * patch_m, slope=0.5)
    t = 0.5 + 0.22 * patches * contrast + fine_amount * fine
    return m.mix(m.color(dark), m.color(light), t) * m.grain(grain)


def _grass(m: _TileMaker) -> np.ndarray:
    return _vegetation(m, [(60, 90, 40), (80, 100, 45)], [(130, 160, 80), (150, 150, 90)],
                       2.0 * m.scale, 1.0)


def _soil(m: _TileMaker) -> np.ndarray:
    tile = _vegetation(m, [(90, 70, 50), (110, 90, 65)], [(160, 135, 100), (170, 150, 120)],
                       1.5 * m.scale, 0.8, fine_amount=0.25, grain=0.3)
    clods = np.clip(m.noise(0.0, 0.4 * m.scale, slope=0.6), 0, None)[..., None]
    return tile * (1.0 - 0.3 * clods)


def _crop(m: _TileMaker) -> np.ndarray:
    spacing = m.snapped(0.8 * m.scale)
    rows = 0.5 + 0.5 * np.cos(2 * np.pi * m.u / spacing)
    plants = np.clip(rows ** 2 + 0.3 * m.noise(0.0, 0.6 * spacing, slope=0.6), 0, 1)
    ground = m.color([(120, 95, 70), (140, 115, 85)])
    leaves = m.color([(90, 130, 50), (120, 140, 60), (160, 150, 70)])
    return m.mix(ground, leaves, plants) * (1 + 0.15 * m.noise(1.0, 20.0)[..., None]) * m.grain(0.1)


def _asphalt(m: _TileMaker) -> np.ndarray:
    base = m.color([(72, 72, 72), (92, 90, 88), (58, 58, 60)])
    patches = 1.0 + 0.12 * m.noise(0.5, 15.0, slope=1.3)[..., None]
    stones = 1.0 + 0.3 * np.clip(m.noise(0.0, 0.08, slope=0.2), -1, 3)[..., None]
    return base * patches * stones


def _facade(m: _TileMaker) -> np.ndarray:
    rng = m.rng
    du = m.snapped(rng.uniform(2.4, 4.0) * m.scale)
    dv = m.snapped(rng.uniform(2.8, 3.4))
    fu, fv = (m.u % du) / du, (m.v % dv) / dv
    w, h = rng.uniform(0.3, 0.6), rng.uniform(0.35, 0.6)
    frame = 0.07 / np.array([du, dv])
    y0 = rng.uniform(0.2, 0.35)
    in_frame = ((np.abs(fu - 0.5) < w / 2 + frame[0]) & (fv > y0 - frame[1])
                & (fv < y0 + h + frame[1]))
    in_glass = (np.abs(fu - 0.5) < w / 2) & (fv > y0) & (fv < y0 + h)
    wall = m.color(_FACADE_COLORS) * (1 + 0.12 * m.noise(0.0, 3.0, slope=1.0))[..., None]
    ncols, nrows = round(m.period / du), round(m.period / dv)
    pane = rng.uniform(0.5, 1.6, (nrows, ncols))[(m.v // dv).astype(int) % nrows,
                                                   (m.u // du).astype(int) % ncols]
    reflection = pane * (1.2 - 0.6 * (fv - y0) / h)
    glass = m.color([(40, 50, 60), (60, 70, 80), (30, 35, 40)]) * reflection[..., None]
    frame_color = m.color([(230, 230, 230), (60, 60, 60), (120, 90, 60)])
    out = np.where(in_frame[..., None], frame_color, wall)
    out = np.where(in_glass[..., None], glass, out)
    slab = np.abs(fv - 0.02) < 0.02
    out = np.where(slab[..., None], out * 0.8, out)
    return out * m.grain(0.08)


def _roof_tiles(m: _TileMaker) -> np.ndarray:
    rng = m.rng
    course = m.snapped(rng.uniform(0.3, 0.45) * m.scale)
    nrows = round(m.period / course)
    nrows += nrows % 2  # an even count keeps the staggering periodic
    course = m.period / nrows
    width = m.snapped(rng.uniform(0.2, 0.35) * m.scale)
    ncols = round(m.period / width)
    row = (m.v // course).astype(int) % nrows
    shift = 0.5 * width * (row % 2)
    col = ((m.u + shift) // width).astype(int) % ncols
    fv = (m.v % course) / course
    fu = ((m.u + shift) % width) / width
    brightness = rng.uniform(0.75, 1.25, (nrows, ncols))[row, col]
    shade = (0.65 + 0.35 * fv) * np.where(np.minimum(fu, 1 - fu) < 0.06, 0.7, 1.0)
    weather = 1 + 0.15 * m.noise(0.5, 12.0, slope=1.2)
    tile = m.color(_TILE_COLORS) * (brightness * shade * weather)[..., None]
    return tile * m.grain(0.06)


def _metal_roof(m: _TileMaker) -> np.ndarray:
    rib = m.snapped(m.rng.uniform(0.4, 0.7) * m.scale)
    fu = (m.u % rib) / rib
    profile = np.where(fu < 0.1, 1.35, 1.0) * np.where(np.abs(fu - 0.12) < 0.03, 0.6, 1.0)
    stains = 1 + 0.1 * m.noise(0.3, 10.0, slope=1.3)
    return m.color(_METAL_COLORS) * (profile * stains)[..., None] * m.grain(0.05)


def _flat_roof(m: _TileMaker) -> np.ndarray:
    sheet = m.snapped(m.rng.uniform(1.0, 2.0) * m.scale)
    seams = np.where(np.minimum(m.u % sheet, sheet - m.u % sheet) < 0.04, 0.75, 1.0)
    stains = 1 + 0.15 * m.noise(0.3, 8.0, slope=1.1)
    gravel = 1 + 0.25 * m.noise(0.0, 0.05, slope=0.1)
    return m.color(_FLAT_COLORS) * (seams * stains * gravel)[..., None] * m.grain(0.05)


def _crown(m: _TileMaker, dark, light, clump_m: float) -> np.ndarray:
    clumps = m.noise(0.05, 4.0 * clump_m, slope=1.1)
    leaves = m.noise(0.0, 0.1, slope=0.3)
    t = 1.0 / (1.0 + np.exp(-2.0 * clumps)) + 0.15 * leaves
    return m.mix(m.color(dark), m.color(light), t) * (0.75 + 0.5 * t[..., None])


def _trunk(m: _TileMaker) -> np.ndarray:
    bark = m.noise(0.0, 0.5, slope=0.8, anisotropy=6.0)
    return m.color([(90, 70, 50), (110, 95, 80)]) * (1 + 0.25 * bark)[..., None]


def restyle(tile: np.ndarray, contrast: float, photo: np.ndarray | None) -> np.ndarray:
    """(n, n, 3) ``tile`` with its deviation from its mean colour scaled by ``contrast``, then
    multiplied by ``photo`` ((n, n, 1) around 1) when given; unchanged for (1, None)."""
    if contrast != 1.0:
        mean = tile.mean(axis=(0, 1), keepdims=True)
        tile = mean + contrast * (tile - mean)
    return tile if photo is None else tile * photo


def build_materials(rng: np.random.Generator, tile_px: int, texel_m: float,
                    texture_scale: float, palette_jitter: float, texture_contrast: float = 1.0,
                    photo_detail: float = 0.0) -> MaterialLibrary:
    """All ``NUM_TEXTURES`` textures of one scene, each a (tile_px, tile_px) tile of ``texel_m``.

    ``texture_contrast`` and ``photo_detail`` restyle every tile (``restyle``; the defaults
    leave the tiles and the draws from ``rng`` as they were)."""
    m = _TileMaker(rng, tile_px, texel_m, texture_scale, palette_jitter)
    builders = {
        GRASS: _grass, SOIL: _soil, CROP: _crop, ASPHALT: _asphalt,
        **{t: _facade for t in FACADES},
        PITCHED_ROOFS[0]: _roof_tiles, PITCHED_ROOFS[1]: _roof_tiles,
        PITCHED_ROOFS[2]: _metal_roof,
        **{t: _flat_roof for t in FLAT_ROOFS},
        CROWN_BROADLEAF: lambda mk: _crown(mk, [(40, 70, 30), (50, 80, 40)],
                                           [(110, 150, 60), (130, 150, 70)], 0.8),
        CROWN_CONIFER: lambda mk: _crown(mk, [(25, 50, 30), (30, 45, 35)],
                                         [(70, 105, 60), (80, 100, 70)], 0.4),
        TRUNK: _trunk,
    }
    tiles = []
    for tex_id in range(NUM_TEXTURES):
        amount = SOIL_DETAIL if tex_id == SOIL else DETAIL
        tile = builders[tex_id](m) * m.detail(amount)
        photo = None
        if photo_detail > 0:   # scale-free 1/f field, log-normal so it stays positive
            photo = np.exp(photo_detail * m.noise(0.0, m.period, slope=1.0))[..., None]
        tile = restyle(tile, texture_contrast, photo)
        tile = np.clip(tile, 0.0, 1.0).astype(np.float32)
        tiles.append(MipTexture.from_tile(tile, texel_m))
    return MaterialLibrary(tuple(tiles))
