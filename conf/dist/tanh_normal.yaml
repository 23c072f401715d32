# Extra baseline: TorchRL's TanhNormal (a Gaussian squashed by tanh onto the action bounds).
name: tanh_normal
sigma: softplus  # softplus: σ² = softplus(x) on the pre-tanh scale | tanh: σ in [1e-4, 1]
