# Default ranges of the synthetic scene generator (pipeline/synth/config.py, SynthConfig).
# Every scene draws each [low, high] range uniformly from its seed; low == high pins a value.
# Widen ranges here for more varied training data; unknown keys are an error.

# Flying height above the terrain's mean level.
altitude_m: [60.0, 200.0]
# Horizontal field of view; the focal length follows from it and the image width.
horizontal_fov_deg: [50.0, 80.0]
# Principal point offset from the image centre, as a fraction of the image size.
principal_point_jitter: [0.0, 0.01]
# Overlap of consecutive nadir images along a flight line.
forward_overlap: [0.7, 0.8]
# Overlap of nadir images on adjacent flight lines.
side_overlap: [0.7, 0.8]
# Share of the views that are oblique.
oblique_share: [0.2, 0.3]
# Oblique camera tilt away from nadir (each view jitters +-2.5 deg around the scene's).
oblique_tilt_deg: [25.0, 40.0]
# Standard deviation of the random roll, pitch and yaw of every view.
attitude_jitter_deg: [0.5, 3.0]
# Standard deviation of the horizontal camera position error.
position_jitter_m: [0.0, 2.0]
# Standard deviation of the relative flying-height error.
altitude_jitter: [0.0, 0.03]
# Standard deviation of the terrain height.
terrain_relief_m: [0.0, 30.0]
# Shortest wavelength of the terrain relief.
terrain_wavelength_m: [150.0, 600.0]
# Mean distance between parallel roads of the road grid.
road_spacing_m: [70.0, 250.0]
# Mean road width (each road varies +-20%).
road_width_m: [5.0, 14.0]
# Share of the road grid's lines that exist.
road_keep_share: [0.4, 1.0]
# Side of the square lots buildings stand on (largest footprint = lot minus a gap).
building_lot_m: [14.0, 40.0]
# Share of lots built on, inside built-up areas.
building_occupancy: [0.0, 0.9]
# Share of the area that is built-up.
urban_share: [0.2, 1.0]
# Eave height above ground; each building draws from this range.
building_height_m: [3.0, 30.0]
# Share of flat roofs among low buildings (tall ones get flat roofs more often).
flat_roof_share: [0.1, 0.8]
# Share of the pitched roofs that are hipped (the others are gabled).
hipped_share: [0.0, 1.0]
# Slope of pitched roofs; each building draws from this range.
roof_pitch_deg: [15.0, 45.0]
# Trees per hectare, averaged over the scene (denser in forest patches).
tree_density_per_ha: [0.0, 80.0]
# Share of the area in forest patches, where trees are five times denser.
forest_share: [0.0, 0.4]
# Tree height; each tree draws from this range.
tree_height_m: [4.0, 22.0]
# Share of conifers (cone crowns) among the trees; the others have round crowns.
conifer_share: [0.0, 1.0]
# Multiplier on the physical size of texture patterns (tiles, windows, grain).
texture_scale: [0.6, 1.6]
# Random deviation of material colours from their base palette.
palette_jitter: [0.05, 0.25]
# Sun height above the horizon.
sun_elevation_deg: [25.0, 75.0]
# Sun direction, counter-clockwise from the world x axis.
sun_azimuth_deg: [0.0, 360.0]
# Share of the light that is ambient (shadowed surfaces receive only this).
ambient: [0.15, 0.45]
# Standard deviation of the per-view log exposure gain.
exposure_jitter: [0.02, 0.08]
# Standard deviation of the per-view, per-channel relative gain.
white_balance_jitter: [0.0, 0.03]
# Standard deviation of the sensor noise in 8-bit levels.
noise_std_dn: [0.5, 4.0]
# Multiplier on every texture's deviation from its mean colour (< 1: low contrast).
texture_contrast: [1.0, 1.0]
# Amplitude of an extra multiplicative 1/f noise on every texture (photograph-like statistics).
photo_detail: [0.0, 0.0]
# Share of the open ground covered by crop rows (a periodic, repetitive pattern).
crop_share: [0.25, 0.25]
# Colour rays per pixel along each axis (anti-aliasing); depth always uses the centre ray.
supersample: 2
# Side of each material's periodic texture tile (a power of two).
texture_tile_px: 1024
# Cast shadow rays towards the sun.
shadows: true
# Quality of the written JPEG images (1-100).
jpeg_quality: 95
# DEPTH_NUM written in the cam files.
depth_num: 192
# Percentiles of a view's ground-truth depths that bound its written depth range.
depth_range_percentiles: [0.0, 100.0]
# The range is [p_low * (1 - margin), p_high * (1 + margin)].
depth_range_margin: 0.05
# Random surface pixels per view used as sparse points for view selection.
tie_points_per_view: 500
# Relative depth agreement for a tie point to count as seen by a view.
tie_depth_tolerance: 0.01
# Source views per reference view in pair.txt.
num_neighbors: 10
# Voxel size of the ground-truth point cloud, in nadir ground sample distances.
gt_voxel_gsd: 0.5
# Most points in the ground-truth cloud: the voxel size doubles until it fits.
gt_max_points: 10000000
