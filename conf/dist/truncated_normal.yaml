# Extra baseline: TorchRL's TruncatedNormal (a Gaussian renormalized on the action bounds).
name: truncated_normal
sigma: softplus  # softplus: σ² = h²·softplus(x), h = half the action range | tanh: σ in [1e-4, h]
