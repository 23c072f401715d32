# @package _global_
# The MuJoCo benchmark of PPO (not in the thesis): PPO at its defaults (conf/algo/ppo.yaml: the
# MuJoCo settings of CleanRL and SB3), Beta against the Gaussian (clip=env: §3.2's approach 1),
# 1M frames, on the 9 tasks Tianshou's and CleanRL's benchmarks share; 9 tasks × 2 dists × 10
# seeds (0–9). Start with 5 seeds (`seed=0,1,2,3,4`), then fill to 10 the groups whose
# intervals leave the verdict undecided.
#   `beta-rl -m +experiment=mujoco_ppo [experiment.scale=quick] [seed=0,1,2,3,4]`
defaults:
  - override /algo: ppo
  - override /env: hopper      # one job without a sweep: the first task

experiment:
  name: mujoco_ppo
  scale: full                  # full | quick
  frames:
    full: ${env.total_frames}  # 1,000,000 per job (Tianshou's and CleanRL's budget)
    quick: 1024
  batch:                       # algo.frames_per_batch, per scale
    full: 2048                 # the PPO default (CleanRL num_steps, SB3 n_steps)
    quick: 512
  compile:                     # algo.compile: the compiled minibatch step pays for its first
    full: true                 # compile only in long runs
    quick: false
  eval_every:
    full: 20000                # 50 evaluations of 10 episodes per run
    quick: 512
  # Fixed before the runs. The metrics (beta-rl-report): the final return (mean of the last 3
  # evaluations) and Tianshou's max average (the best evaluation of the run; Tianshou takes the
  # best of the 10-seed mean curve), each per distribution as the IQM with its interval, and
  # the frames to the threshold below.
  # Thresholds: a run reaches its task at its first evaluation at or above the threshold.
  # Rule: half of Tianshou's published PPO figure at 1M frames (examples/mujoco/README.md, PPO
  # table, Tianshou (1M) column, max average over 10 seeds, gym 0.17.3 MuJoCo -v3/-v2 tasks):
  # Hopper 2609.3, Walker2d 3588.5, HalfCheetah 5783.9, Ant 3258.4, Humanoid 787.1,
  # InvertedDoublePendulum 9231.3, InvertedPendulum 1000.0, Swimmer 66.7; Reacher's returns are
  # negative (-4.1 published), so twice it there.
  thresholds:
    hopper: 1304.65
    walker2d: 1794.25
    halfcheetah: 2891.95
    ant: 1629.2
    humanoid: 393.55
    inverted_double_pendulum: 4615.65
    inverted_pendulum: 500.0
    swimmer: 33.35
    reacher: -8.2
  # The verdict per task, the project's one rule (as fig4_3.yaml): Beta is better than the
  # Gaussian when the interval of P(Beta > Gaussian) of the final return lies above 0.5 or that
  # of the frames ratio Beta / Gaussian to the threshold below 1, and worse on neither; worse
  # likewise with the roles swapped; otherwise undecided. The max average is reported beside
  # the final return (Tianshou's and CleanRL's figures are on it); it decides nothing. Over the
  # tasks: the normalized IQM, performance profiles and P(Beta > Gaussian) of the final return.

total_frames: ${experiment.frames.${experiment.scale}}
algo:
  frames_per_batch: ${experiment.batch.${experiment.scale}}
  compile: ${experiment.compile.${experiment.scale}}
eval:
  interval_frames: ${experiment.eval_every.${experiment.scale}}

hydra:
  sweep:
    dir: runs/sweeps/${experiment.name}_${experiment.scale}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      env: hopper,walker2d,halfcheetah,ant,humanoid,inverted_double_pendulum,inverted_pendulum,swimmer,reacher
      dist: beta,gaussian
      seed: 0,1,2,3,4,5,6,7,8,9
