# @package _global_
# Chosen by `beta-rl-report --tuning` from fig4_1_tune_curves.csv:
# the best mean final return (97.9) over seeds 100,101,102,103,104,105,106,107 among 20 settings.
# Command-line overrides still win.
algo:
  lr_actor: 0.003
  lr_critic: 0.3
  normalize_advantage: true
