# DH-RMVSNet with the channels of the paper's table 1: 32-channel cells, ConvGR head, no gate.
feature:
  stem_channels: [16, 16]
  channels: 32
  out_channels: 32
  head: conv_gn_relu
regularizer:
  hidden_channels: [32, 32, 32, 32, 32]
  cost_skip: false
view_gate: false
