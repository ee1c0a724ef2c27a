# The paper's dynamic consistency check (D2HC-RMVSNet, section 5): lambda 200, tau 1.8 summed
# over all neighbours, as tuned for DTU objects seen from all around. On aerial blocks the
# default (lambda from the hypothesis spacing, tau per visible neighbour) scores higher
# (bench/filter_sweep.py). Use: d2hc run SCENE OUT --config configs/filter_paper.yaml
filter:
  check: dynamic
  dynamic_lambda: 200.0
  dynamic_tau: 1.8
  dynamic_tau_scaling: none
  dynamic_depth_steps: null
