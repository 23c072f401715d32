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
  # Fixed before the runs: a run reaches its task at its first evaluation at or above
  # the threshold; `beta-rl-report` gives frames to it per run and the Beta / Gaussian ratio.
  # Rule: half of the better distribution's final return (mean of the last 3 evaluations; with
  # 3 seeds the IQM is the mean) in this project's earlier 3-seed ACER runs (replay ratio 4),
  # docs/results-pages/fig4_2_acer.md, "Earlier runs": InvertedPendulum 1000.0 (both, 100k frames),
  # InvertedDoublePendulum 9359.7 (Beta, 200k), Humanoid 662.6 (Beta, 500k, last 3 evaluations).
  thresholds:
    inverted_pendulum: 500.0
    inverted_double_pendulum: 4679.85
    humanoid: 331.3
  # The thesis' claims these runs judge (`beta-rl-report claims`; the rule is in
  # beta_rl/report/claims.py): each compares group `better`, the one the thesis says is better,
  # with group `than`, among the runs `within`, at the threshold above of their task;
  # `earlier`: the verdict before that rule, where it differs.
  claims:
    C6:
      says: ACER, Beta better than the Gaussian on all three tasks, the Gaussian unstable (§4.2)
      compare:
        - {within: env=inverted_pendulum, better: dist=beta, than: dist=gaussian}
        - {within: env=inverted_double_pendulum, better: dist=beta, than: dist=gaussian}
        - {within: env=humanoid, better: dist=beta, than: dist=gaussian}
      note: >-
        "the Gaussian unstable" is not one of the rule's two metrics; the fall-back shares and
        P(Beta falls back less) are in docs/results/fig4_2_acer.md.
  # A run falls back when an evaluation after its first one at or above the threshold lies below
  # it; its fall-back share is the fraction of those later evaluations below it (the thesis: the
  # Gaussian "plummets ..., then repeats"). Humanoid needs at least 5 seeds per distribution.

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
