# @package _global_
# Figure 4.2, on-policy (thesis §4.2): TRPO with modular_rl's battery settings (conf/algo/trpo.yaml:
# max_kl 0.01, cg_damping 0.1, GAE 0.995/0.97, 64-64 tanh; frames per batch per task) on
# InvertedPendulum, InvertedDoublePendulum and Humanoid; 3 tasks × 2 dists × 10 seeds (0–9).
#   beta-rl -m +experiment=fig4_2_trpo [experiment.scale=quick]
defaults:
  - override /algo: trpo

experiment:
  name: fig4_2_trpo
  scale: full                  # full | quick
  frames:
    full: ${env.total_frames}  # 1,000,000 per job (Tianshou's TRPO benchmarks' budget)
    quick: 2000
  batch:                       # algo.frames_per_batch, per scale
    full: ${oc.select:experiment.batch.tasks.${env.name},5000}  # the figure's tasks, else 5,000
    quick: 1000
    tasks:  # modular_rl's battery, as in conf/algo_env/trpo_<env>.yaml
      inverted_pendulum: 5000
      inverted_double_pendulum: 15000
      humanoid: 50000
  eval_every:
    full: 50000
    quick: 1000
  # Fixed before the runs: a run reaches its task at its first evaluation at or above
  # the threshold; `beta-rl-report` gives frames to it per run and the Beta / Gaussian ratio.
  # Rule: half of the better distribution's final return (mean of the last 3 evaluations; with
  # 3 seeds the IQM is the mean) in this project's earlier 3-seed TRPO runs,
  # docs/results-pages/fig4_2_trpo.md, "Earlier runs": InvertedPendulum 1000.0 (both, 250k frames), InvertedDoublePendulum 9341.0
  # (Beta, 1M), Humanoid 575.8 (Beta, 1M).
  thresholds:
    inverted_pendulum: 500.0
    inverted_double_pendulum: 4670.5
    humanoid: 287.9
  # The thesis' claims these runs judge (`beta-rl-report claims`; the rule is in
  # beta_rl/report/claims.py): each compares group `better`, the one the thesis says is better,
  # with group `than`, among the runs `within`, at the threshold above of their task;
  # `earlier`: the verdict before that rule, where it differs.
  claims:
    C3:
      says: TRPO on InvertedPendulum, the Gaussian slightly better than Beta (§4.2)
      compare:
        - {within: env=inverted_pendulum, better: dist=gaussian, than: dist=beta}
    C4:
      says: TRPO on InvertedDoublePendulum, Beta slightly better than the Gaussian (§4.2)
      compare:
        - {within: env=inverted_double_pendulum, better: dist=beta, than: dist=gaussian}
      earlier: supported (read on the final return alone; Beta is the slower to the threshold)
    C5:
      says: TRPO on Humanoid, Beta about 2× faster than the Gaussian (§4.2)
      compare:
        - {within: env=humanoid, better: dist=beta, than: dist=gaussian}
      earlier: reversed (read on the frames to 287.9 alone; Beta ends higher)

total_frames: ${experiment.frames.${experiment.scale}}
algo:
  frames_per_batch: ${experiment.batch.${experiment.scale}}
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
