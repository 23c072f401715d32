# Extra baseline: TorchRL's TruncatedNormal (a Gaussian renormalized on the action bounds).
name: truncated_normal
# softplus: σ² = h²·softplus(x), h = half the action range | tanh: σ in [1e-4, h]. algo=acer:
# tanh (conf/algo_dist/).
sigma: softplus
sigma_init: null  # σ/h at a zero network output (null: √softplus(0) ≈ 0.83 for softplus, 0.5 for tanh)
