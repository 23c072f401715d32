# The Beta policy (thesis §3.3): α, β = softplus(x) + 1 (§4), rescaled to the action bounds.
name: beta
