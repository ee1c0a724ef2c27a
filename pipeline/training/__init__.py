"""Training DH-RMVSNet: samples from scenes with ground-truth depth, the loop, checkpoints."""
