# A dense city of tall buildings flown high: deep occlusions, long shadows, large depth ranges.
building_height_m: [15.0, 60.0]
building_occupancy: [0.7, 0.95]
urban_share: [0.8, 1.0]
flat_roof_share: [0.6, 0.9]
altitude_m: [160.0, 220.0]
tree_density_per_ha: [0.0, 20.0]
