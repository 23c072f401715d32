# @package _global_
# Figure 4.1 (thesis §4.1): the simple actor-critic (400 RBF features, 1-step TD) with the Beta and
# the Gaussian policy (clipping approach 1) on MountainCarContinuous and Pendulum, each with the
# settings its tuning protocol chose (+experiment=fig4_1_tune; conf/tuned/); 2 tasks × 2 dists ×
# 10 seeds (0–9, apart from the selection seeds 100–107).
#   beta-rl -m hydra/launcher=joblib +experiment=fig4_1                     # the full grid (40 jobs)
#   beta-rl -m +experiment=fig4_1 experiment.scale=quick                    # a smoke test (minutes)
#   beta-rl-report runs/sweeps/fig4_1_full/<time> --threshold -400          # Pendulum's target
defaults:
  - override /algo: ac

experiment:
  name: fig4_1
  scale: full                  # full | quick
  frames:                      # total_frames of each job, per scale
    full: ${env.total_frames}  # the env's budget: Pendulum 400,000, MountainCar 200,000 (the thesis
                               # gives none)
    quick: 2000
  eval_every:                  # eval.interval_frames, per scale
    full: 10000
    quick: 1000
  # Fixed before the runs: the metric is the final return (the mean of the last 3 evaluations);
  # a run counts as reaching its task when an evaluation is at or above the threshold.
  thresholds:
    pendulum: -400
    mountaincar: 80
  # The thesis' claims these runs judge (`beta-rl-report claims`; the rule is in
  # beta_rl/report/claims.py): each compares group `better`, the one the thesis says is better,
  # with group `than`, among the runs `within`, at the threshold above of their task;
  # `earlier`: the verdict before that rule, where it differs.
  claims:
    C1:
      says: Beta converges faster than the Gaussian on MountainCarContinuous (§4.1)
      compare:
        - {within: env=mountaincar, better: dist=beta, than: dist=gaussian}
      earlier: reversed (read on the frames to 80 alone; Beta ends higher)
    C2:
      says: Beta converges faster than the Gaussian on Pendulum (§4.1)
      compare:
        - {within: env=pendulum, better: dist=beta, than: dist=gaussian}
      earlier: not supported (read on the frames to −400 alone; the Gaussian ends higher)

total_frames: ${experiment.frames.${experiment.scale}}
resume: auto  # rerun with the same hydra.sweep.dir=... to continue a stopped sweep
eval:
  interval_frames: ${experiment.eval_every.${experiment.scale}}

hydra:
  sweep:
    dir: runs/sweeps/${experiment.name}_${experiment.scale}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      env: mountaincar,pendulum
      dist: beta,gaussian
      seed: 0,1,2,3,4,5,6,7,8,9
