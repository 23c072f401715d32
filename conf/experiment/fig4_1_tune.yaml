# @package _global_
# The tuning protocol behind Figure 4.1 (thesis §4.1): one grid, budget and selection rule for the
# Beta policy and its Gaussian baseline (clipping approach 1), per task, in two stages.
# Stage 1 (this preset): every setting on selection seeds 100–102. Stage 2: the 3 best settings
# of each (task, dist) on seeds 103–107 too. Rule: the highest mean over the selection seeds of
# the final return (the mean of the last 3 evaluations); a setting without stage 2's seeds cannot
# win. All selection seeds are apart from the reported seeds 0–9 (+experiment=fig4_1). (Stage 2
# was added, for both tasks and both distributions, after stage 1 alone had picked a Beta rate
# that never reached MountainCar's goal on 2 of the 10 reported seeds; docs/results/fig4_1.md.)
# The Gaussian gets its σ choices of §4 on top (σ² by softplus, or σ in [1e-4, h] by tanh) and
# two initial σ (0.5·h, 0.8·h): 4 times Beta's grid. MountainCar's grid also has
# algo.normalize_advantage ∈ {false, true} for both distributions (the actor's TD error divided by
# its running RMS: added after the diagnosis of Beta's failed seeds there, docs/results/fig4_1.md);
# Pendulum's was run with false only. The winners are the conf/tuned/ac_<env>_<dist>.yaml defaults.
#   beta-rl -m hydra/launcher=joblib +experiment=fig4_1_tune        # stage 1: 300 jobs
#   beta-rl -m hydra/launcher=joblib +experiment=fig4_1_tune env=mountaincar \
#       algo.normalize_advantage=true                                # stage 1, MountainCar: +150
#   beta-rl -m hydra/launcher=joblib +experiment=fig4_1_tune env=E +fig4_1_variant=V \
#       algo.lr_actor=A algo.lr_critic=C seed=103,104,105,106,107    # stage 2: per finalist
#   beta-rl-report --tuning STAGE1_SWEEP STAGE2_SWEEP... --write-tuned conf/tuned
# The committed curves (docs/results/fig4_1_tune_curves.csv, both stages) stand for the sweeps:
#   beta-rl-report --tuning docs/results/fig4_1_tune_curves.csv --write-tuned conf/tuned
defaults:
  - override /algo: ac
  - override /logger: csv
  - override /tuned: null  # the grid's runs start from the groups' values, not from earlier winners

experiment:
  name: fig4_1_tune
  scale: full                  # full | quick
  frames:                      # total_frames of each job, per scale
    full: 200000               # the selection budget, both tasks (MountainCar's reported budget;
                               # Pendulum's reported runs have 400,000)
    quick: 2000
  eval_every:                  # the rule reads the last 3: 160,000, 180,000, 200,000 frames
    full: 20000
    quick: 1000

total_frames: ${experiment.frames.${experiment.scale}}
resume: auto  # rerun with the same hydra.sweep.dir=... to continue a stopped sweep
eval:
  interval_frames: ${experiment.eval_every.${experiment.scale}}

hydra:
  sweep:
    dir: runs/sweeps/${experiment.name}_${experiment.scale}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      env: pendulum,mountaincar
      +fig4_1_variant: beta,gaussian_softplus_050,gaussian_softplus_080,gaussian_tanh_050,gaussian_tanh_080
      algo.lr_actor: 0.001,0.003,0.01,0.03,0.1
      algo.lr_critic: 0.3,1.0
      seed: 100,101,102
