# Photographic-like texture statistics: every material carries a strong scale-free (1/f) field,
# as photographs of real ground do, instead of clean procedural patterns; wider palette jitter
# and more sensor noise. Everything else as configs/synth_default.yaml.
photo_detail: [0.35, 0.5]
palette_jitter: [0.15, 0.35]
noise_std_dn: [2.0, 5.0]
