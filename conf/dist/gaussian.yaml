# The Gaussian policy (thesis §3.1) on a bounded action space.
name: gaussian
clip: env        # §3.2 approach 1: the env gets clip(a), log π uses the unclipped a.
                 # action: approach 2: clip(a) is sent, stored and used in log π (more biased).
# softplus: the network models σ² = h²·softplus(x) (§4), h = half the action range.
# tanh: σ squashed into [1e-4, h] (the ACER setting of §4.2). algo=acer: tanh (conf/algo_dist/).
sigma: softplus
sigma_init: null  # σ/h at a zero network output (null: √softplus(0) ≈ 0.83 for softplus, 0.5 for tanh)
