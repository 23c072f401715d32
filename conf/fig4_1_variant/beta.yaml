# @package _global_
# The Beta policy (α, β = softplus + 1, §4): no σ to choose.
defaults:
  - override /dist: beta
