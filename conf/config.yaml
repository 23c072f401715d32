# beta-rl's root config. Every option group has its own folder; `beta-rl GROUP=OPTION` picks one.
defaults:
  - algo: ac          # ac (thesis §4.1) | trpo (§4.2, on-policy) | acer (§4.2, off-policy) | ppo
  - dist: beta        # beta | gaussian | tanh_normal | truncated_normal | beta_mixture
  - model: mlp        # mlp | conv (the networks' observation input; env=atv picks conv)
  - env: pendulum     # pendulum | mountaincar | inverted_pendulum | inverted_double_pendulum |
                      # humanoid | hopper | halfcheetah | walker2d | ant | swimmer | reacher | atv
  - logger: wandb     # wandb (offline) | csv | tensorboard | none
  # Settings of one algorithm for one task or one distribution, if any: TRPO's batch per task
  # (algo_env/trpo_<env>.yaml), ACER's Gaussian σ (algo_dist/acer_<dist>.yaml).
  - optional algo_env: ${algo}_${env}
  - optional algo_dist: ${algo}_${dist}
  # Per-(algo, env, dist) settings chosen by a tuning protocol, if any (conf/tuned/, written by
  # beta-rl-report --tuning; conf/experiment/fig4_1_tune.yaml); command-line overrides still win.
  - optional tuned: ${algo}_${env}_${dist}
  - override hydra/help: beta_rl  # `beta-rl --help` (conf/hydra/help/beta_rl.yaml)
  - _self_

seed: 0                            # seeds torch, numpy, the environments and the RBF features
total_frames: ${env.total_frames}  # environment steps to train for (the env's default budget)
device: auto                       # auto (CUDA when available, else CPU) | cpu | cuda | cuda:N
threads: auto                      # torch intra-op threads of the run's learner: auto = the cores
                                   # this job may use ÷ the jobs its launcher runs at once (joblib's
                                   # n_jobs), at most the cores idle at its start (load average);
                                   # the processes it starts (collector workers, ACER's extra
                                   # learners) use 1 (beta_rl/threads.py)
log_interval_frames: 2000          # log training metrics every this many frames
resume: null                       # a checkpoint to continue from, or auto: this run
                                   # directory's newest if any (set hydra.run.dir), else a fresh start
replay_ratio: 4                    # acer: Poisson mean of off-policy updates per on-policy one
                                   # (0: on-policy ACER; the thesis: 8 on MuJoCo, 0.25/1/4 on ATV)

checkpoint:
  interval_frames: 10000  # write <run_dir>/checkpoints/last.pt every this many frames and at the end
  keep: 2                 # numbered checkpoints kept beside it (checkpoints/frames_<N>.pt)
  replay_mb: 256          # acer: checkpoints hold the replay buffer while it is at most this many
                          # MB (0: never; a resumed run without it refills the buffer first)

eval:
  interval_frames: 10000  # evaluate the deterministic policy (mean action) every this many frames
  episodes: 10            # episodes per evaluation (run in parallel, on seeds apart from training)
  video: false            # save one evaluation episode as <run_dir>/eval.gif at the end

hydra:
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${algo.name}_${dist.name}_${env.name}_s${seed}
  sweep:
    dir: runs/sweeps/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${algo.name}_${dist.name}_${env.name}_s${seed}
  job:
    name: cli  # the run directory's log file (cli.log) and a SLURM job's name
    chdir: false
  callbacks:
    failed_jobs:             # a multirun's failed jobs, from their FAILED files, whatever the
      _target_: beta_rl.app.FailedJobs  # launcher (joblib workers, SLURM jobs): the command exits 1
    preflight:               # bad input stops a run (a sweep) before its directory is written
      _target_: beta_rl.app.Preflight
