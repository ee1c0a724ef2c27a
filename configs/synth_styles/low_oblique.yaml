# A low flight with many strongly oblique views: wide baselines relative to depth, large depth
# ranges inside a view, facades seen at grazing angles.
altitude_m: [45.0, 70.0]
oblique_share: [0.5, 0.6]
oblique_tilt_deg: [35.0, 42.0]
horizontal_fov_deg: [50.0, 70.0]
