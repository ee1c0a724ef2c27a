# Steep, rough terrain with a village: relief drawn at twice the default's most and kept at the
# generator's cap (peaks a quarter of the flying height), at wavelengths a fifth of the
# default's, so slopes are steeper everywhere.
terrain_relief_m: [40.0, 70.0]
terrain_wavelength_m: [50.0, 120.0]
altitude_m: [130.0, 200.0]
urban_share: [0.05, 0.3]
building_height_m: [3.0, 12.0]
