# Which survey styles may be used to choose a setting (tuning) and which only judge one
# (held_out: never used to pick a threshold, a weight or a default). Every style file is listed
# once (pipeline.synth.config.style_roles checks it).
tuning: [photographic, repetitive_fields, dense_highrise]
held_out: [low_contrast, mountain, forest, low_oblique]
