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
  # Fixed before the runs: a run reaches the task at its first evaluation at or above
  # the threshold; `beta-rl-report` gives frames to it per run and the Beta / Gaussian ratio.
  # Rule: half of the best final return (mean of the last 3 evaluations, 3 seeds) over both
  # distributions and the three replay ratios in this project's earlier runs,
  # docs/results-pages/fig4_3.md, "Earlier runs" (50,000 frames): Gaussian at r = 4, 44.1 (an untrained policy scores ~2).
  # One value for every replay ratio: thresholds are per task.
  thresholds:
    atv: 22.05
  # The thesis' claims these runs judge (`beta-rl-report claims`; the rule is in
  # beta_rl/report/claims.py): each compares group `better`, the one the thesis says is better,
  # with group `than`, among the runs `within`, at the threshold above of their task;
  # `earlier`: the verdict before that rule, where it differs.
  claims:
    C7:
      says: ATV, Beta better than the Gaussian at every replay ratio (§4.3)
      compare:
        - {within: replay_ratio=0.25, better: dist=beta, than: dist=gaussian}
        - {within: replay_ratio=1, better: dist=beta, than: dist=gaussian}
        - {within: replay_ratio=4, better: dist=beta, than: dist=gaussian}
    C8:
      says: ATV, higher replay ratios help Beta, not the Gaussian (§4.3)
      compare:
        - {within: dist=beta, better: replay_ratio=4, than: replay_ratio=0.25}
        - {within: dist=gaussian, better: replay_ratio=4, than: replay_ratio=0.25,
           thesis: no better}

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
