# @package _global_
# Figure 4.1 (thesis §4.1): the simple actor-critic (400 RBF features, 1-step TD) with the Beta and
# the Gaussian policy on MountainCarContinuous and Pendulum; 2 tasks × 2 dists × 3 seeds.
#   beta-rl -m +experiment=fig4_1                          # the full grid (12 jobs)
#   beta-rl -m +experiment=fig4_1 experiment.scale=quick   # the same grid as a smoke test (minutes)
defaults:
  - override /algo: ac

experiment:
  name: fig4_1
  scale: full                  # full | quick
  frames:                      # total_frames of each job, per scale
    full: ${env.total_frames}  # 400,000 (this project's budget; the thesis gives none)
    quick: 2000
  eval_every:                  # eval.interval_frames, per scale
    full: 10000
    quick: 1000

total_frames: ${experiment.frames.${experiment.scale}}
eval:
  interval_frames: ${experiment.eval_every.${experiment.scale}}

hydra:
  sweep:
    dir: runs/sweeps/${experiment.name}_${experiment.scale}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      env: mountaincar,pendulum
      dist: beta,gaussian
      seed: 0,1,2
