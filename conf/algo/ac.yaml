# The simple actor-critic of thesis §4.1: 400 random RBF features, a linear actor and a linear
# critic on them, advantage = 1-step TD error (Eq. 2.7, k = 1). No replay, no asynchrony, no
# natural gradient; plain SGD for both. See beta_rl/trainers/actor_critic.py for how updates are
# batched.
name: ac
_target_: beta_rl.trainers.actor_critic.ActorCritic  # the trainer (beta_rl.trainers.loop.Algorithm)
num_envs: 32          # copies of the task stepped together; one update per step of all copies
gamma: 0.995          # discount (thesis §4, all tasks)
entropy_coeff: 0.001  # entropy bonus weight (thesis §4, all tasks)
lr_actor: 0.1         # SGD, actor: the tuning protocol's choice for Beta on Pendulum (the default
                      # job); conf/tuned/ac_<env>_<dist>.yaml holds the other combinations' choices
lr_critic: 1.0        # SGD, critic (semi-gradient TD(0)); likewise
max_grad_norm: 10     # gradient-norm clip, actor and critic apart: bounds an SGD step. The Gaussian's
                      # score (a − μ)/σ² reached norms of 10³ on Pendulum (then NaN); Beta's stayed < 3
normalize_advantage: false  # true: the actor's TD error divided by its running RMS (not in §4.1).
                            # The fig4_1 protocol chose it for Beta on MountainCar (conf/tuned/)
rbf:
  components: 100                    # features per bandwidth: 4 × 100 = 400 (§4.1)
  bandwidths: [5.0, 2.0, 1.0, 0.5]   # RBF γ values used by the thesis' author
  samples: 10000                     # observations used to standardize the state
