# The coarse-to-fine sweep's narrow pass (model/weights/d2hc_aerial_narrow.pt): the shipped
# network's weights fine-tuned to rank 8 depths per pixel, spaced half the coarse sweep's step in
# inverse depth, around the coarse depth of the frozen shipped network run on the crops halved.
model:
  feature: {stem_channels: [16, 32], channels: 32, out_channels: 32, head: conv}
  regularizer: {hidden_channels: [16, 16, 16, 16, 8], cost_skip: true}
  view_gate: true
init_checkpoint: model/weights/d2hc_aerial.pt
narrow:
  sampling: {num_hypotheses: 8, step_ratio: 0.5}
  coarse_checkpoint: null
  coarse_depths: [48, 128]
synth:
  first_seed: 1000
  num_scenes: 16
  views_per_scene: 20
  # both sizes: the narrow pass runs at full size behind a coarse sweep at half of it
  sizes: [[768, 576], [384, 288]]
  new_scene_every_steps: 50
  initial_scenes: 4
samples:
  crop_size: [112, 80]
  num_views: 3
  neighbor_pool: 5
depth: {num_depths: 64, spacing: inverse_depth}
validation:
  synth_seeds: [9000, 9001]
  views_per_scene: 12
  sizes: [[768, 576]]
  reference_views: 1
  depth: {num_depths: 64, spacing: inverse_depth}
  num_source_views: 4
  folders: {roots: [], list_file: null}
batch_size: 2
steps: 800
learning_rate: 0.0003
warmup_steps: 50
lr_decay_per_epoch: 0.9
steps_per_epoch: 200
checkpoint_every_steps: 50
log_every_steps: 10
