# @package _global_
# Chosen by `beta-rl-report --tuning` from the sweep fig4_1_tune_full/2026-12-15:
# the best mean final return (-161.1) over seeds 100,101,102 among 40 settings.
# Command-line overrides still win.
algo:
  lr_actor: 0.01
dist:
  sigma_init: 0.8
