# Extra baseline: TorchRL's TanhNormal (a Gaussian squashed by tanh onto the action bounds).
name: tanh_normal
# softplus: σ² = softplus(x) on the pre-tanh scale | tanh: σ in [1e-4, 1]. algo=acer: tanh
# (conf/algo_dist/).
sigma: softplus
sigma_init: null  # σ/h at a zero network output (null: √softplus(0) ≈ 0.83 for softplus, 0.5 for tanh)
