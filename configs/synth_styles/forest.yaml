# Woodland: dense, tall trees over most of the area (rough, self-occluding surfaces).
tree_density_per_ha: [150.0, 300.0]
forest_share: [0.5, 0.8]
tree_height_m: [10.0, 30.0]
urban_share: [0.0, 0.15]
altitude_m: [90.0, 200.0]
