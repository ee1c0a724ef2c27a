# Farmland: most open ground under periodic crop rows (repetitive texture that invites
# off-by-one-period matches), few buildings, sparse trees.
crop_share: [0.7, 0.85]
urban_share: [0.0, 0.1]
building_occupancy: [0.0, 0.3]
tree_density_per_ha: [0.0, 10.0]
forest_share: [0.0, 0.05]
terrain_relief_m: [0.0, 8.0]
