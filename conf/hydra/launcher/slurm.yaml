# SLURM through submitit (the `cluster` extra): a sweep is one SLURM job array, one task per job.
#   beta-rl -m hydra/launcher=slurm hydra.launcher.partition=NAME +experiment=fig4_2_trpo
# Any field of the plugin's submitit_slurm can be set the same way (account, qos, gres, setup,
# additional_parameters, ...). Job logs and pickles go to <sweep dir>/.submitit/<job id>/.
# Preemption, requeue and time limits: docs/tutorials/slurm.md.
defaults:
  - submitit_slurm
  - _self_

timeout_min: 720       # wall-clock limit per job, 12 h (a 1M-frame Humanoid run: 15-80 min here)
cpus_per_task: 4       # trpo/acer: the learner and its collector processes (set algo.num_workers
                       # to match: `auto` counts the node's cores, not the job's); ac: one process
mem_gb: 8              # per job: every collector process holds its own torch
array_parallelism: 64  # jobs of the array running at once (the plugin's default: 256)
# SIGUSR2 comes this many seconds before the time limit (sbatch --signal=USR2@N): the job
# finishes its iteration, checkpoints, and submitit requeues it. It must exceed one iteration
# plus an evaluation and a checkpoint (a 50,000-frame Humanoid TRPO batch: about a minute).
signal_delay_s: 120
# Requeues at the time limit (submitit's count; the plugin's default 0 never requeues): each
# requeued job continues from its checkpoint, so a run longer than timeout_min goes on.
max_num_timeout: 10
