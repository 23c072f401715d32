# The simple actor-critic of thesis §4.1: 400 random RBF features, a linear actor and a linear
# critic on them, advantage = 1-step TD error (Eq. 2.7, k = 1). No replay, no asynchrony, no
# natural gradient. See beta_rl/trainers/actor_critic.py for how updates are batched.
name: ac
num_envs: 32          # copies of the task stepped together; one update per step of all copies
gamma: 0.995          # discount (thesis §4, all tasks)
entropy_coeff: 0.001  # entropy bonus weight (thesis §4, all tasks)
lr_actor: 0.1         # Adam, actor: best of {0.01, 0.03, 0.1} for Beta on Pendulum (README, Results)
lr_critic: 0.3        # Adam, critic (this project's choice, the same for every dist)
rbf:
  components: 100                    # features per bandwidth: 4 × 100 = 400 (§4.1)
  bandwidths: [5.0, 2.0, 1.0, 0.5]   # RBF γ values used by the thesis' author
  samples: 10000                     # observations used to standardize the state
