# The shipped model's recipe: released dims + plane-sweep skip, synthetic aerial scenes.
model:
  feature: {stem_channels: [16, 32], channels: 32, out_channels: 32, head: conv}
  regularizer: {hidden_channels: [16, 16, 16, 16, 8], cost_skip: true}
  view_gate: true
synth:
  first_seed: 1000
  num_scenes: 40
  views_per_scene: 20
  sizes: [[384, 288]]
  new_scene_every_steps: 100
  initial_scenes: 3
samples:
  crop_size: [112, 80]
  num_views: 3
  neighbor_pool: 5
depth: {num_depths: 64, spacing: inverse_depth}
validation:
  synth_seeds: [9000, 9001]
  views_per_scene: 12
  sizes: [[384, 288]]
  reference_views: 2
  depth: {num_depths: 128, spacing: inverse_depth}
  num_source_views: 4
  # Held-out scene folders with ground-truth depth (e.g. BlendedMVS: roots [/data/BlendedMVS],
  # list_file validation_list.txt), beside or instead of the synthetic seeds.
  folders: {roots: [], list_file: null}
batch_size: 2
steps: 20000
learning_rate: 0.001
lr_decay_per_epoch: 0.9
steps_per_epoch: 500
checkpoint_every_steps: 100
log_every_steps: 10
