# DH-RMVSNet with the authors' released dims (REFERENCE §2): 198,706 parameters.
feature:
  stem_channels: [16, 32]
  channels: 32
  out_channels: 32
  head: conv
regularizer:
  hidden_channels: [16, 16, 16, 16, 8]
  cost_skip: false
view_gate: true
