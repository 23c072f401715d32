# @package _global_
# Chosen by `beta-rl-report --tuning` from fig4_1_tune_curves.csv:
# the best mean final return (95.0) over seeds 100,101,102,103,104,105,106,107 among 80 settings.
# Command-line overrides still win.
algo:
  lr_actor: 0.01
dist:
  sigma: tanh
  sigma_init: 0.8
