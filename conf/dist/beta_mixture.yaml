# A mixture of K Beta policies (beta_rl.distributions.BetaMixture): the multimodal policy the thesis
# points to for multimodal rewards (§3.2: "one might need to consider the use of a mixture model")
# and names as future work (Chapter 5: "mixtures of Beta distributions for multimodal stochastic
# policies"). K weights per state; each component a Beta per action dimension with
# α, β = softplus(x) + 1 (§4), rescaled to the action bounds. Works with algo=ac and algo=trpo.
name: beta_mixture
components: 2    # K >= 1 (K = 1 is dist=beta); the network has K·(1 + 2·action_dim) outputs
