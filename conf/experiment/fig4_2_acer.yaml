# @package _global_
# Figure 4.2, off-policy (thesis §4.2): ACER (replay ratio 8 as in the thesis' MuJoCo runs, c = 10,
# δ = 1, Gaussian σ in [1e-4, h]) on InvertedPendulum, InvertedDoublePendulum and Humanoid; the
# learning rate of each job drawn log-uniformly from [1e-4, 5e-4] (the paper's range),
# reproducibly from its seed; 3 tasks × 2 dists × 10 seeds (0–9; for Humanoid at least 5:
# `env=humanoid seed=0,1,2,3,4`).
#   beta-rl -m +experiment=fig4_2_acer [experiment.scale=quick]
defaults:
  - override /algo: acer

experiment:
  name: fig4_2_acer
  scale: full                  # full | quick
  frames:
    full: ${env.total_frames}  # 1,000,000 per job
    quick: 1600
  compile:                     # algo.compile, per scale: the one compiled update graph (4–5x
    full: true                 # the updates/s of the reference, benchmarks/RESULTS.md) pays for its
    quick: false               # first-update compile only in long runs
  eval_every:
    full: 20000
    quick: 800
  # Fixed before the runs (issue 15): a run reaches its task at its first evaluation at or above
  # the threshold; `beta-rl-report` gives frames to it per run and the Beta / Gaussian ratio.
  # Rule: half of the better distribution's final return (mean of the last 3 evaluations; with
  # 3 seeds the IQM is the mean) in this project's earlier 3-seed ACER runs (replay ratio 4),
  # README "ACER on the MuJoCo tasks": InvertedPendulum 1000.0 (both, 100k frames),
  # InvertedDoublePendulum 9359.7 (Beta, 200k), Humanoid 662.6 (Beta, 500k, last 3 evaluations).
  thresholds:
    inverted_pendulum: 500.0
    inverted_double_pendulum: 4679.85
    humanoid: 331.3
  # The verdict of C6, fixed on 2026-12-21 at 16:18 UTC, before any run of these reruns had
  # finished (the first two, InvertedPendulum seed 0 of each distribution, were at 40% of their
  # budget; their progress bars had shown evaluations of 1,000 for both).
  # "Better" as in fig4_3.yaml: A is better than B when the interval of P(A > B) of the final
  # return lies above 0.5 or that of the frames ratio A / B below 1, and worse on neither.
  # "Unstable" (the thesis: the Gaussian "plummets ..., then repeats"): a run falls back when an
  # evaluation after its first one at or above the threshold lies below the threshold; its
  # fall-back share is the fraction of those later evaluations below it (runs that never reach
  # the threshold have none). The Gaussian is less stable on a task when the interval of
  # P(Beta's share < the Gaussian's) lies above 0.5.
  # C6 (Beta better on all three, the Gaussian unstable): supported if Beta is better on all
  # three tasks and the Gaussian less stable on at least two; reversed if the Gaussian is better
  # on all three; otherwise not supported. Humanoid needs at least 5 seeds per distribution.

total_frames: ${experiment.frames.${experiment.scale}}
replay_ratio: 8
algo:
  lr: ${loguniform:1e-4,5e-4,${seed}}  # log-uniform in [1e-4, 5e-4], drawn from the seed
  compile: ${experiment.compile.${experiment.scale}}
eval:
  interval_frames: ${experiment.eval_every.${experiment.scale}}

hydra:
  sweep:
    dir: runs/sweeps/${experiment.name}_${experiment.scale}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      env: inverted_pendulum,inverted_double_pendulum,humanoid
      dist: beta,gaussian
      seed: 0,1,2,3,4,5,6,7,8,9
