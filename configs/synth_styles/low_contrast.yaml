# Low-contrast surfaces under flat light: textures at a third of their usual deviation from
# their mean colour, high ambient light (overcast), a low sun and little sensor noise.
texture_contrast: [0.25, 0.4]
ambient: [0.55, 0.75]
sun_elevation_deg: [20.0, 35.0]
noise_std_dn: [0.5, 1.5]
