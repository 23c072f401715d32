# PPO with the clipped surrogate (Schulman et al. 2017) from TorchRL's ClipPPOLoss and GAE; not in
# the thesis. Defaults: the MuJoCo settings of CleanRL's ppo_continuous_action.py and SB3's PPO,
# which agree on every number below unless a comment says otherwise.
name: ppo
_target_: beta_rl.trainers.ppo.PPO  # the trainer (beta_rl.trainers.loop.Algorithm)
num_workers: 2          # collector processes (auto: one per CPU core; 1: the collector runs in
                        # this process); a sweep that fills the cores runs faster with 1
envs_per_worker: 8      # copies of the task per worker, stepped as one batched env: 16 in all,
                        # 128 steps each per batch (this project's choice; CleanRL and SB3: 1 env
                        # of 2048 steps, Tianshou 64 envs). The policy's and TorchRL's cost per
                        # batched step is shared by the copies: 2 x 8 collects a batch in about 45%
                        # of the time of 1 x 8 (benchmarks/RESULTS.md)
frames_per_batch: 2048  # frames per collected batch (CleanRL num_steps, SB3 n_steps)
epochs: 10              # passes over each batch (CleanRL update_epochs, SB3 n_epochs)
minibatch_size: 64      # (SB3 batch_size; CleanRL 2048 / num_minibatches 32)
lr: 0.0003              # one Adam (eps 1e-5, CleanRL) over policy and value, like ACER's lr
anneal_lr: true         # lr decays linearly to 0 over total_frames (CleanRL; SB3: constant)
gamma: 0.99             # discount (CleanRL, SB3). The thesis' 0.995 is for its TRPO/ACER runs;
                        # PPO users compare against these defaults
lmbda: 0.95             # GAE λ (CleanRL gae_lambda, SB3 gae_lambda)
clip_epsilon: 0.2       # ε of the clipped ratio (CleanRL clip_coef, SB3 clip_range)
normalize_advantage: true  # standardize Â per minibatch (CleanRL norm_adv, SB3)
entropy_coeff: 0.0      # entropy bonus (CleanRL ent_coef, SB3 ent_coef); the entropy is logged anyway
critic_coeff: 0.5       # value-loss weight (CleanRL vf_coef, SB3 vf_coef)
loss_critic_type: l2    # (V − V^target)² (SB3's F.mse_loss; CleanRL's has a further 0.5) | smooth_l1 | l1
clip_value: null        # clip V to ±this around its value at collection (SB3 clip_range_vf=None).
                        # CleanRL clips at 0.2 but also normalizes rewards; on raw rewards that
                        # bound would hold the critic back
max_grad_norm: 0.5      # global gradient-norm clip (CleanRL, SB3)
hidden: [64, 64]        # tanh MLPs of policy and value (CleanRL, SB3 MlpPolicy for MuJoCo)
compile: true           # torch.compile the minibatch step (loss, gradient, clipping) as one graph;
                        # the first update compiles it (seconds), then each step is a few times
                        # faster than eager; false: the same step eager
