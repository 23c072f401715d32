# @package _global_
# Chosen by `beta-rl-report --tuning` from the sweep fig4_1_tune_mc/run:
# the best mean final return (96.3) over seeds 100,101,102 among 10 settings.
# Command-line overrides still win.
algo:
  lr_actor: 0.03
