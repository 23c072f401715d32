# TRPO (Schulman et al. 2015) as the thesis ran it (§4.2, on-policy), with modular_rl's settings.
name: trpo
_target_: beta_rl.trainers.trpo.TRPO  # the trainer (beta_rl.trainers.loop.Algorithm)
num_workers: auto       # collector processes (auto: one per CPU core)
envs_per_worker: 16      # copies of the task per worker, stepped as one batched env (per task:
                        # conf/algo_env/trpo_<env>.yaml)
frames_per_batch: 5000  # frames per policy step (modular_rl's battery; per task: conf/algo_env/)
max_kl: 0.01            # trust region δ on the mean KL (modular_rl)
cg_iters: 10            # conjugate-gradient iterations (modular_rl)
cg_damping: 0.1         # Fisher damping (modular_rl)
max_backtracks: 10      # line-search halvings (modular_rl)
accept_ratio: 0.1       # minimal actual / expected improvement (modular_rl)
gamma: 0.995            # discount (thesis §4)
lmbda: 0.97             # GAE λ (modular_rl)
entropy_coeff: 0.001    # entropy bonus (thesis §4)
hidden: [64, 64]        # tanh MLP for policy and value (modular_rl)
lr_critic: 0.001        # Adam, value function (this project's choice)
critic_epochs: 5        # Adam epochs over each batch (this project's choice)
critic_minibatch: 256   # (this project's choice)
