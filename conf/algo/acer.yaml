# ACER for continuous actions (Wang et al. 2016, Algorithm 3) as the thesis ran it (§4.2,
# off-policy). The replay ratio is the top-level `replay_ratio` (beta-rl algo=acer replay_ratio=4).
name: acer
_target_: beta_rl.trainers.acer.ACER  # the trainer (beta_rl.trainers.loop.Algorithm)
num_workers: auto          # collector processes (auto: one per CPU core; the paper: 4 CPU workers)
envs_per_worker: 8         # copies of the task per worker, stepped as one batched env
segment_length: 50         # steps per stored trajectory segment (Wang et al.: k = 50 on MuJoCo)
segments_per_update: 1     # segments in each gradient update (the paper: one per worker update)
buffer_frames: 100000      # replay capacity, in frames (stored as segments; with learners > 1,
                           # all learners' replays together)
replay_start_frames: 10000 # no off-policy updates before the buffer holds this many frames (with
                           # learners > 1: before each learner's holds its 1/learners share)
lr: 0.0003                 # one Adam for the whole network, policy, V and A (the paper samples
                           # log-uniform [1e-4, 5e-4])
gamma: 0.995               # discount (thesis §4)
lmbda: 1.0                 # λ of the Retrace traces c = λ·min(1, ρ^(1/d))
truncation: 10             # c, importance-weight truncation (Wang et al.; the thesis author: 5)
delta: 1.0                 # trust region δ on kᵀz (Wang et al.)
sdn_samples: 5             # n, actions sampled for the stochastic dueling network's baseline
average_decay: 0.995       # α of the average policy network φ_avg ← α φ_avg + (1 − α) φ (thesis)
entropy_coeff: 0.001       # entropy bonus (thesis §4)
use_opc: true              # Q^opc in the policy gradient (Wang et al.), else Q^ret
max_grad_norm: 40          # gradient-norm clipping, policy and critic apart (Wang et al. clip)
hidden: [64, 64]           # tanh MLPs of the policy, V and A (this project's choice, as TRPO)
compile: false             # torch.compile the loss and its gradient as one graph (dist=beta and
                           # dist=gaussian, whose terms have closed forms; other dists run eager);
                           # the first update compiles, so the long presets (fig4_2_acer, fig4_3)
                           # turn it on
learners: 1                # Hogwild learner processes (Wang et al.'s asynchronous setup), each with
                           # its own envs_per_worker copies and replay, updating one shared model;
                           # > 1 ignores num_workers; runs are reproducible only with 1
