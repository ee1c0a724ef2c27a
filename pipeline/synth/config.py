"""Ranges the synthetic scene generator samples from, and the values one scene drew.

``SynthConfig`` holds (low, high) ranges: every scene draws its own value of each uniformly
from its seed (``sample_scene_params``), so a wide config gives varied training data and a
range with low == high pins a value (tests use that for flat, empty worlds). Units are in the
field names; shares are fractions in [0, 1]; angles are degrees.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import yaml

from configs import PRESET_DIR
from configs.loader import ConfigError, load_yaml

Range = tuple[float, float]


@dataclass(frozen=True)
class SynthConfig:
    """Sampling ranges (low, high) for a procedural aerial scene, plus fixed output settings."""

    # Camera and flight.
    altitude_m: Range = (60.0, 200.0)
    """Flying height above the terrain's mean level."""
    horizontal_fov_deg: Range = (50.0, 80.0)
    """Horizontal field of view; the focal length follows from it and the image width."""
    principal_point_jitter: Range = (0.0, 0.01)
    """Principal point offset from the image centre, as a fraction of the image size."""
    forward_overlap: Range = (0.70, 0.80)
    """Overlap of consecutive nadir images along a flight line."""
    side_overlap: Range = (0.70, 0.80)
    """Overlap of nadir images on adjacent flight lines."""
    oblique_share: Range = (0.20, 0.30)
    """Share of the views that are oblique."""
    oblique_tilt_deg: Range = (25.0, 40.0)
    """Oblique camera tilt away from nadir (each view jitters +-2.5 deg around the scene's)."""
    attitude_jitter_deg: Range = (0.5, 3.0)
    """Standard deviation of the random roll, pitch and yaw of every view."""
    position_jitter_m: Range = (0.0, 2.0)
    """Standard deviation of the horizontal camera position error."""
    altitude_jitter: Range = (0.0, 0.03)
    """Standard deviation of the relative flying-height error."""

    # Terrain and roads.
    terrain_relief_m: Range = (0.0, 30.0)
    """Standard deviation of the terrain height."""
    terrain_wavelength_m: Range = (150.0, 600.0)
    """Shortest wavelength of the terrain relief."""
    road_spacing_m: Range = (70.0, 250.0)
    """Mean distance between parallel roads of the road grid."""
    road_width_m: Range = (5.0, 14.0)
    """Mean road width (each road varies +-20%)."""
    road_keep_share: Range = (0.4, 1.0)
    """Share of the road grid's lines that exist."""

    # Buildings.
    building_lot_m: Range = (14.0, 40.0)
    """Side of the square lots buildings stand on (largest footprint = lot minus a gap)."""
    building_occupancy: Range = (0.0, 0.9)
    """Share of lots built on, inside built-up areas."""
    urban_share: Range = (0.2, 1.0)
    """Share of the area that is built-up."""
    building_height_m: Range = (3.0, 30.0)
    """Eave height above ground; each building draws from this range."""
    flat_roof_share: Range = (0.1, 0.8)
    """Share of flat roofs among low buildings (tall ones get flat roofs more often)."""
    hipped_share: Range = (0.0, 1.0)
    """Share of the pitched roofs that are hipped (the others are gabled)."""
    roof_pitch_deg: Range = (15.0, 45.0)
    """Slope of pitched roofs; each building draws from this range."""

    # Vegetation.
    tree_density_per_ha: Range = (0.0, 80.0)
    """Trees per hectare, averaged over the scene (denser in forest patches)."""
    forest_share: Range = (0.0, 0.4)
    """Share of the area in forest patches, where trees are five times denser."""
    tree_height_m: Range = (4.0, 22.0)
    """Tree height; each tree draws from this range."""
    conifer_share: Range = (0.0, 1.0)
    """Share of conifers (cone crowns) among the trees; the others have round crowns."""

    # Appearance.
    texture_scale: Range = (0.6, 1.6)
    """Multiplier on the physical size of texture patterns (tiles, windows, grain)."""
    palette_jitter: Range = (0.05, 0.25)
    """Random deviation of material colours from their base palette."""
    sun_elevation_deg: Range = (25.0, 75.0)
    """Sun height above the horizon."""
    sun_azimuth_deg: Range = (0.0, 360.0)
    """Sun direction, counter-clockwise from the world x axis."""
    ambient: Range = (0.15, 0.45)
    """Share of the light that is ambient (shadowed surfaces receive only this)."""
    exposure_jitter: Range = (0.02, 0.08)
    """Standard deviation of the per-view log exposure gain."""
    white_balance_jitter: Range = (0.0, 0.03)
    """Standard deviation of the per-view, per-channel relative gain."""
    noise_std_dn: Range = (0.5, 4.0)
    """Standard deviation of the sensor noise in 8-bit levels."""
    texture_contrast: Range = (1.0, 1.0)
    """Multiplier on every texture's deviation from its mean colour (< 1: low-contrast
    surfaces such as hazy, overcast or uniform materials)."""
    photo_detail: Range = (0.0, 0.0)
    """Amplitude of an extra multiplicative 1/f noise (two texels to the tile's period) on every
    texture: the scale-free statistics of photographs instead of patterned materials."""
    crop_share: Range = (0.25, 0.25)
    """Share of the open ground covered by crop rows (a periodic, repetitive pattern)."""

    # Fixed settings (not sampled).
    supersample: int = 2
    """Colour rays per pixel along each axis (anti-aliasing); depth always uses the centre ray."""
    texture_tile_px: int = 1024
    """Side of each material's periodic texture tile (a power of two)."""
    shadows: bool = True
    """Cast shadow rays towards the sun."""
    jpeg_quality: int = 95
    """Quality of the written JPEG images (1-100)."""
    depth_num: int = 192
    """DEPTH_NUM written in the cam files."""
    depth_range_percentiles: Range = (0.0, 100.0)
    """Percentiles of a view's ground-truth depths that bound its written depth range."""
    depth_range_margin: float = 0.05
    """The range is [p_low * (1 - margin), p_high * (1 + margin)]."""
    tie_points_per_view: int = 500
    """Random surface pixels per view used as sparse points for view selection."""
    tie_depth_tolerance: float = 0.01
    """Relative depth agreement for a tie point to count as seen by a view."""
    num_neighbors: int = 10
    """Source views per reference view in pair.txt."""
    gt_voxel_gsd: float = 0.5
    """Voxel size of the ground-truth point cloud, in nadir ground sample distances."""
    gt_max_points: int = 10_000_000
    """Most points in the ground-truth cloud: the voxel size doubles until it fits."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple):  # every tuple field is a (low, high) range
                lo, hi = value
                if not lo <= hi:
                    raise ConfigError(f"synth config: {f.name} must be (low, high) with "
                                      f"low <= high, got {value}")
        for name in ("forward_overlap", "side_overlap"):
            lo, hi = getattr(self, name)
            if not (0.0 <= lo and hi < 0.99):
                raise ConfigError(f"synth config: {name} must lie in [0, 0.99), got {(lo, hi)}")
        if self.oblique_tilt_deg[1] + 0.5 * self.horizontal_fov_deg[1] > 85.0:
            raise ConfigError("synth config: oblique_tilt_deg + horizontal_fov_deg / 2 must stay "
                              "below 85 deg (views must not see the horizon)")
        if self.supersample < 1:
            raise ConfigError(f"synth config: supersample must be >= 1, got {self.supersample}")
        tile = self.texture_tile_px
        if tile < 16 or tile & (tile - 1):
            raise ConfigError("synth config: texture_tile_px must be a power of two >= 16, "
                              f"got {tile}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError("synth config: jpeg_quality must lie in [1, 100], "
                              f"got {self.jpeg_quality}")
        if self.depth_num < 2:
            raise ConfigError(f"synth config: depth_num must be >= 2, got {self.depth_num}")
        lo, hi = self.depth_range_percentiles
        if not 0.0 <= lo < hi <= 100.0:
            raise ConfigError("synth config: depth_range_percentiles must satisfy "
                              f"0 <= low < high <= 100, got {(lo, hi)}")
        if self.gt_voxel_gsd <= 0 or self.gt_max_points < 1 or self.tie_points_per_view < 1:
            raise ConfigError("synth config: gt_voxel_gsd must be > 0, gt_max_points and "
                              "tie_points_per_view >= 1")


@dataclass(frozen=True)
class SceneParams:
    """The values one scene drew from a ``SynthConfig`` (same names): one number per field,
    except the per-object ranges (building and tree heights, roof pitch), kept as ranges."""

    altitude_m: float
    horizontal_fov_deg: float
    principal_point_jitter: float
    forward_overlap: float
    side_overlap: float
    oblique_share: float
    oblique_tilt_deg: float
    attitude_jitter_deg: float
    position_jitter_m: float
    altitude_jitter: float
    terrain_relief_m: float
    terrain_wavelength_m: float
    road_spacing_m: float
    road_width_m: float
    road_keep_share: float
    building_lot_m: float
    building_occupancy: float
    urban_share: float
    building_height_m: tuple[float, float]
    flat_roof_share: float
    hipped_share: float
    roof_pitch_deg: tuple[float, float]
    tree_density_per_ha: float
    forest_share: float
    tree_height_m: tuple[float, float]
    conifer_share: float
    texture_scale: float
    palette_jitter: float
    sun_elevation_deg: float
    sun_azimuth_deg: float
    ambient: float
    exposure_jitter: float
    white_balance_jitter: float
    noise_std_dn: float
    flight_heading_deg: float
    """Direction of the flight lines, counter-clockwise from the world x axis."""
    # Drawn after the fields above, so that adding them left every older field's draw as it was.
    texture_contrast: float = 1.0
    photo_detail: float = 0.0
    crop_share: float = 0.25


# Ranges that stay ranges per scene: every building / tree draws its own value inside them.
_PER_OBJECT = ("building_height_m", "roof_pitch_deg", "tree_height_m")


def sample_scene_params(config: SynthConfig, rng: np.random.Generator) -> SceneParams:
    """Draw one scene's values uniformly from the config's ranges (per-object ranges kept)."""
    values = {}
    for f in dataclasses.fields(SceneParams):
        if f.name == "flight_heading_deg":
            values[f.name] = float(rng.uniform(0.0, 360.0))
        elif f.name in _PER_OBJECT:
            values[f.name] = tuple(float(v) for v in getattr(config, f.name))
        else:
            lo, hi = getattr(config, f.name)
            values[f.name] = float(rng.uniform(lo, hi))
    return SceneParams(**values)


def load_synth_config(path: str | Path | None) -> SynthConfig:
    """The config in YAML file ``path`` (defaults for missing keys), or the defaults for None."""
    return SynthConfig() if path is None else load_yaml(SynthConfig, path)


STYLE_DIR = PRESET_DIR / "synth_styles"
"""Survey styles: ``NAME.yaml`` overrides some ranges of the defaults; ``roles.yaml`` says which
styles tune settings and which are held out (never used to choose one)."""


def style_names() -> list[str]:
    """The styles under ``STYLE_DIR``, sorted."""
    return sorted(p.stem for p in STYLE_DIR.glob("*.yaml") if p.stem != "roles")


def style_roles() -> dict[str, list[str]]:
    """``{"tuning": [...], "held_out": [...]}`` from ``roles.yaml``; ConfigError when a style
    has no role, two roles, or a role names no style file."""
    roles = yaml.safe_load((STYLE_DIR / "roles.yaml").read_text())
    if not isinstance(roles, dict) or set(roles) != {"tuning", "held_out"}:
        raise ConfigError(f"{STYLE_DIR / 'roles.yaml'}: expected the keys tuning and held_out")
    listed = [name for names in roles.values() for name in names]
    if sorted(listed) != style_names():
        raise ConfigError(f"{STYLE_DIR / 'roles.yaml'}: roles {sorted(listed)} must name each of "
                          f"the styles {style_names()} once")
    return {key: list(names) for key, names in roles.items()}


def load_style(name: str) -> SynthConfig:
    """The ``SynthConfig`` of style ``name`` ("default": the built-in defaults)."""
    if name == "default":
        return SynthConfig()
    if name not in style_names():
        raise ConfigError(f"unknown synth style {name!r}; expected default or one of "
                          f"{style_names()}")
    return load_yaml(SynthConfig, STYLE_DIR / f"{name}.yaml")
