# @package _global_
# Figure 4.3 (thesis §4.3): ACER on the off-road ATV task at replay ratios 0.25, 1 and 4, Beta
# against Gaussian; the learning rate drawn log-uniformly from [1e-4, 5e-4] per job from its seed;
# 3 ratios × 2 dists × 5 seeds (0–4). One collector process with 16 vehicles: the batched task is cheap,
# the learner is the cost, so two jobs can share 2 cores (hydra/launcher=joblib).
#   beta-rl -m +experiment=fig4_3 [experiment.scale=quick]
defaults:
  - override /algo: acer
  - override /env: atv

experiment:
  name: fig4_3
  scale: full                  # full | quick
  frames:
    full: ${env.total_frames}  # 500,000 per job
    quick: 1600
  compile:                     # algo.compile, per scale: the one compiled update graph (4–5x
    full: true                 # the updates/s of the reference, benchmarks/RESULTS.md) pays for its
    quick: false               # first-update compile only in long runs
  eval_every:
    full: 10000
    quick: 800
  # Fixed before the runs (issue 15): a run reaches the task at its first evaluation at or above
  # the threshold; `beta-rl-report` gives frames to it per run and the Beta / Gaussian ratio.
  # Rule: half of the best final return (mean of the last 3 evaluations, 3 seeds) over both
  # distributions and the three replay ratios in this project's earlier runs, README "ACER on the
  # off-road ATV task" (50,000 frames): Gaussian at r = 4, 44.1 (an untrained policy scores ~2).
  # One value for every replay ratio: thresholds are per task.
  thresholds:
    atv: 22.05
  # The verdicts of C7 and C8, fixed on 2026-12-21 with r = 0.25 in, before any r = 1 or 4 run
  # had finished.
  # The two metrics are the report's: the final return (P(A > B), rliable interval) and the frames
  # to the threshold (A / B, interval). A is better than B when P's interval lies above 0.5 or
  # the frames ratio's lies below 1, and worse on neither.
  # C7 (Beta better at every ratio), `beta-rl-report CURVES --panel replay_ratio`: supported if
  # Beta is better than the Gaussian at all three ratios; reversed if the Gaussian is better at
  # all three; otherwise not supported.
  # C8 (higher ratios help Beta, not the Gaussian), `--panel dist --versus replay_ratio`, r = 4
  # against r = 0.25 in each distribution: supported if r = 4 is better for Beta and not for the
  # Gaussian; reversed if better for the Gaussian and not for Beta; otherwise not supported.

total_frames: ${experiment.frames.${experiment.scale}}
algo:
  lr: ${loguniform:1e-4,5e-4,${seed}}
  compile: ${experiment.compile.${experiment.scale}}
  num_workers: 1
  envs_per_worker: 16
eval:
  interval_frames: ${experiment.eval_every.${experiment.scale}}

hydra:
  sweep:
    dir: runs/sweeps/${experiment.name}_${experiment.scale}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      replay_ratio: 0.25,1,4
      dist: beta,gaussian
      seed: 0,1,2,3,4
